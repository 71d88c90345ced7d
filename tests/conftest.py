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


@pytest.fixture(scope="session")
def smoke_unet_policy():
    """Factory: (down_dims=None) -> (policy, params, rng) of the Push-T smoke config's U-Net policy (20 low-dim
    observations, 2-dim actions, uniform statistics over the 512-pixel workspace), every parameter moved off its
    init (GroupNorm's 1 / 0 included), so that each term of the network shows in a comparison; rng: the NumPy
    generator that drew the statistics, for the test's observations."""
    import jax.numpy as jnp

    from configs import pusht
    from dp_jax import normalizer
    from dp_jax.policy import DiffusionPolicy

    def make(down_dims=None):
        config = pusht.get_config("smoke")
        if down_dims is not None:
            config.policy.unet.down_dims = down_dims
        rng = np.random.default_rng(0)
        stats = {
            "obs": normalizer.fit_limits(rng.uniform(0, 512, (50, 20))),
            "action": normalizer.fit_limits(rng.uniform(0, 512, (50, 2))),
        }
        policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
        params = policy.init(jax.random.PRNGKey(0), {"obs": jnp.zeros((1, 2, 20))})
        leaves, tree = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
        params = jax.tree.unflatten(tree, [v + 0.1 * jax.random.normal(k, v.shape) for v, k in zip(leaves, keys)])
        return policy, params, rng

    return make


@pytest.fixture(scope="session")
def two_view_smoke_policy():
    """(policy, params, obs) of the Push-T smoke image config with two 40x40 views ("left", "right"; 32x32 crops)
    and a (1, To) batch of observations."""
    import jax
    import jax.numpy as jnp

    from configs import pusht
    from dp_jax import normalizer
    from dp_jax.policy import DiffusionPolicy

    config = pusht.get_config("smoke_image")
    config.policy.image_keys, config.policy.crop_shape = ("left", "right"), (32, 32)
    stats = {k: normalizer.fit_limits(np.array([[0.0, 0.0], [512.0, 512.0]])) for k in ("agent_pos", "action")}
    policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
    rng = np.random.default_rng(5)
    obs = {k: jnp.asarray(rng.integers(0, 256, (1, 2, 40, 40, 3)), jnp.uint8) for k in ("left", "right")}
    obs["agent_pos"] = jnp.asarray(rng.uniform(0, 512, (1, 2, 2)), jnp.float32)
    return policy, policy.init(jax.random.PRNGKey(0), obs), obs
