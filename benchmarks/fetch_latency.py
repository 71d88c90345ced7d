r"""How long the exported two-view call's result takes to reach the host, three ways.

  python benchmarks/fetch_latency.py [--samplers=ddim1,ddim16] [--calls=200] [--out=fetch.json] [--commit=SHA]

Why: on an H100 the DDIM-1 call's last kernel ended 1.1-1.2 ms before the call returned (call_timeline.py's
"tail"), and a call with device-resident observations took 2.84 ms where its dispatch and its wait took 1.73
(benchmarks/NOTES.md, session 41). What is left after the GPU finishes is copying a (1, Ta, 10) float32 chunk
to the host. The ways timed, each on the same compiled call (bf16, im2col ResNets and U-Net, the runtime's
defaults but its output), p50 and p99 ms over --calls calls with numpy observations, as a robot host calls it:

- "asarray": ``np.asarray(result)``, what ``ExportedPolicy.__call__`` did before this probe (``host_output=False``);
- "async": ``result.copy_to_host_async()`` right after the dispatch, so the copy is queued behind the kernels
  while the host waits, then ``np.asarray``;
- "pinned_host": the call compiled to write its result into pinned host memory (``out_shardings`` with
  ``memory_kind="pinned_host"``; ``ExportedPolicy``'s default since this probe), then ``np.asarray``; only where
  the device has that memory.

For each way, "ready_to_host": the same calls split at ``block_until_ready``, the ms from the result being
computed to the numpy array. The "tiny" rows time the same three ways on ``2 * x`` of a (1, 8, 10) float32 device
array: the fixed cost of a fetch, without the policy.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import flags
from two_view_policy import make_policy, random_obs

from dp_jax import cli, train
from dp_jax.export import write_artifact
from dp_jax.runtime import ExportedPolicy, pinned_host_memory

_SAMPLERS = flags.DEFINE_list("samplers", ["ddim1", "ddim16"], "DDIM settings ddim<steps> to time.")
_CALLS = flags.DEFINE_integer("calls", 200, "Timed calls per way and split (after 5 warm-up calls).")
_OUT = flags.DEFINE_string("out", None, "JSON output path.")
_COMMIT = flags.DEFINE_string("commit", None, "Commit SHA to record (default: git HEAD).")
PROBE_ERRORS = (jax.errors.JaxRuntimeError, ValueError, TypeError, NotImplementedError)  # a way the card cannot do


def time_way(call, prepare, way: str, calls: int) -> dict:
    """p50/p99 ms of whole calls (prepare() -> args, call(*args) -> result, to numpy), and of ready -> host."""

    def once(split: bool) -> float:
        t0 = time.perf_counter()
        out = call(*prepare())
        if way == "async":
            out.copy_to_host_async()
        if split:
            out.block_until_ready()
            t0 = time.perf_counter()
        np.asarray(out)
        return (time.perf_counter() - t0) * 1e3

    for _ in range(5):
        once(False)
    whole = np.array([once(False) for _ in range(calls)])
    ready_to_host = np.array([once(True) for _ in range(calls)])
    return {
        "way": way,
        "call_p50_ms": float(np.percentile(whole, 50)),
        "call_p99_ms": float(np.percentile(whole, 99)),
        "ready_to_host_p50_ms": float(np.percentile(ready_to_host, 50)),
        "ready_to_host_p99_ms": float(np.percentile(ready_to_host, 99)),
    }


def policy_calls(exported: ExportedPolicy, obs: dict, key: np.ndarray) -> dict:
    """{way: (call, prepare)} for the exported call: prepare checks and packs the observations as the runtime does."""
    prepare = lambda: exported._arguments(obs, key)[1:]
    args = exported._arguments(obs, key)
    compiled, weights = exported._compiled(exported._fn.call, args)
    ways = {
        "asarray": (lambda *a: compiled(weights, *a), prepare),
        "async": (lambda *a: compiled(weights, *a), prepare),
    }
    if pinned_host_memory() is not None:
        try:
            to_host, _ = exported._compiled(exported._fn.call, args, to_host=True)
            ways["pinned_host"] = (lambda *a: to_host(weights, *a), prepare)
        except PROBE_ERRORS as e:
            ways["pinned_host"] = f"{type(e).__name__}: {str(e)[:300]}"
    return ways


def tiny_calls() -> dict:
    """{way: (call, prepare)} for 2 * x on a device-resident (1, 8, 10) float32 array."""
    x = jax.device_put(np.ones((1, 8, 10), np.float32))
    double = jax.jit(lambda v: 2 * v)
    ways = {"asarray": (double, lambda: (x,)), "async": (double, lambda: (x,))}
    sharding = pinned_host_memory()
    if sharding is not None:
        ways["pinned_host"] = (jax.jit(lambda v: 2 * v, out_shardings=sharding), lambda: (x,))
    return ways


def run_ways(name: str, ways: dict, rows: list) -> None:
    """Times each way of ways {way: (call, prepare) or the error that building it raised} into rows."""
    for way, built in ways.items():
        if isinstance(built, str):
            row = {"call": name, "way": way, "error": built}
        else:
            try:
                row = {"call": name, **time_way(*built, way, _CALLS.value)}
            except PROBE_ERRORS as e:
                row = {"call": name, "way": way, "error": f"{type(e).__name__}: {str(e)[:300]}"}
        rows.append(row)
        print(
            f"{name:6s} {way:12s} "
            + (row.get("error") or "call p50 {call_p50_ms:.3f} (p99 {call_p99_ms:.3f}), ready->host p50 "
               "{ready_to_host_p50_ms:.3f} (p99 {ready_to_host_p99_ms:.3f}) ms".format(**row))
        )  # fmt: skip
        if _OUT.value:
            train.write_json_atomic(Path(_OUT.value), {**train.provenance(_COMMIT.value), "rows": rows})


def main(argv):
    del argv
    platform = {"gpu": "cuda"}.get(jax.default_backend(), jax.default_backend())
    rows: list = []
    run_ways("tiny", tiny_calls(), rows)
    policy, params, obs_spec, n_obs = make_policy((96, 96), "bfloat16", "im2col", "dot_sums", "im2col")
    obs, key = random_obs(obs_spec, 1, n_obs, np.random.default_rng(1)), np.array([1, 2], np.uint32)
    for setting in _SAMPLERS.value:
        if not setting.startswith("ddim"):
            raise ValueError(f"--samplers: {setting!r} is not ddim<steps>")
        with tempfile.TemporaryDirectory() as tmp:
            out = write_artifact(
                policy, params, "square", obs_spec, Path(tmp) / "policy", "ddim", int(setting[4:]), (platform,)
            )
            run_ways(setting, policy_calls(ExportedPolicy(out), obs, key), rows)


if __name__ == "__main__":
    cli.run(main)
