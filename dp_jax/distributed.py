"""Multi-process (multi-host) start-up: `jax.distributed.initialize` from the cluster's environment variables.

Two ways to describe a job of several processes (one per host, each seeing its local GPUs):

* SLURM: ``srun`` sets ``SLURM_JOB_ID`` and ``SLURM_NTASKS`` (> 1); JAX reads the coordinator, process count and
  index from SLURM itself.
* Explicit: ``DP_JAX_COORDINATOR=host:port``, ``DP_JAX_NUM_PROCESSES=N`` and ``DP_JAX_PROCESS_ID=i`` (0 <= i < N),
  the same on every host except the index.

A single process needs neither. After start-up ``jax.devices()`` lists every process's devices, and the training
loop's mesh (``dp_jax.training.make_mesh``) spans them all.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

EXPLICIT = ("DP_JAX_COORDINATOR", "DP_JAX_NUM_PROCESSES", "DP_JAX_PROCESS_ID")


def initialize_args(environ: Mapping[str, str]) -> dict | None:
    """Keyword arguments for jax.distributed.initialize described by environ; None for a single process.

    Raises ValueError naming the variable when the explicit description is incomplete or inconsistent.
    """
    given = [k for k in EXPLICIT if environ.get(k)]
    if given:
        missing = [k for k in EXPLICIT if k not in given]
        if missing:
            raise ValueError(
                f"{given[0]} is set but {missing[0]} is not (a multi-process job needs all of {EXPLICIT})"
            )
        try:
            n, i = int(environ["DP_JAX_NUM_PROCESSES"]), int(environ["DP_JAX_PROCESS_ID"])
        except ValueError:
            raise ValueError("DP_JAX_NUM_PROCESSES and DP_JAX_PROCESS_ID must be integers") from None
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"DP_JAX_PROCESS_ID={i} must be in [0, DP_JAX_NUM_PROCESSES={n})")
        if ":" not in environ["DP_JAX_COORDINATOR"]:
            raise ValueError(f"DP_JAX_COORDINATOR={environ['DP_JAX_COORDINATOR']!r} must be host:port")
        return {"coordinator_address": environ["DP_JAX_COORDINATOR"], "num_processes": n, "process_id": i}
    if environ.get("SLURM_JOB_ID") and int(environ.get("SLURM_NTASKS", "1")) > 1:
        return {}  # JAX's SLURM cluster detection fills in the rest
    return None


def initialize_from_env(environ: Mapping[str, str] = os.environ) -> bool:
    """Starts jax.distributed when environ describes a multi-process job. Returns whether it did."""
    args = initialize_args(environ)
    if args is None:
        return False
    import jax

    jax.distributed.initialize(**args)
    return True
