"""Test-wide settings that must be in place before JAX starts."""

import json
import os
import re
import tempfile

# One persistent compilation cache for the whole run, shared by both xdist workers and the commands the tests start
# (they inherit the variable): many tests compile the same programs in separate processes (the smoke policies, the
# MJX rollouts). It also keeps the tests' programs out of the user's ~/.cache/dp_jax. A value set by the caller
# (an empty one turns the cache off) is kept.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "dp_jax_tests_xla"))

import jax
import numpy as np
import pytest


def pytest_configure(config):
    """The CPU suite is compile-bound: with LLVM's backend at -O0 the EMA test compiles its three training steps in
    32 s instead of 60 s. Bitwise checks compare programs compiled alike (a command a test starts inherits the flag);
    the realtime tests, which time the policy against the control period, keep the optimized backend. Set before any
    test starts JAX's backend."""
    flags = os.environ.get("XLA_FLAGS", "")
    selects_realtime = re.search(r"(?<!not )\brealtime\b", config.option.markexpr or "")
    if not selects_realtime and "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()


@pytest.fixture(scope="session")
def write_untrained_checkpoint():
    """Factory: (workdir, config, steps) -> workdir holding checkpoints of a freshly initialised keypoint policy.

    For tests of what reads checkpoints (export, sweeps), where training is not what is tested.
    """
    from dp_jax import checkpoint, normalizer, training
    from dp_jax.policy import DiffusionPolicy

    def write(workdir, config, steps=(1,)):
        rng = np.random.default_rng(0)
        stats = {
            "obs": normalizer.fit_limits(rng.uniform(0, 512, (50, 20))),
            "action": normalizer.fit_limits(rng.uniform(0, 512, (50, 2))),
        }
        policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
        optimizer = training.make_optimizer(config)
        example = {"obs": np.zeros((1, config.n_obs_steps, 20), np.float32)}
        state = training.create_train_state(policy, optimizer, jax.random.PRNGKey(0), example)
        meta = {
            "stats": normalizer.stats_to_json(stats),
            "obs_shapes": {"obs": [20]},
            "obs_dtypes": {"obs": "float32"},
            "action_dim": 2,
        }
        ckpt = checkpoint.Checkpointer(workdir)
        for step in steps:
            ckpt.save(step, state, json.loads(config.to_json_best_effort()), meta)
        ckpt.close()
        return workdir

    return write
