"""benchmarks/cuda_policy.py's split of a DDIM call (an XLA prelude, then U-Net plan steps and DDIM updates) gives
the policy's own predict_action."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import cuda_policy

from configs import pusht
from dp_jax import normalizer
from dp_jax.policy import DiffusionPolicy


def test_prelude_then_plan_steps_is_predict_action():
    config = pusht.get_config("smoke")  # a (32, 64, 128) U-Net over Tp = 16, low-dim observations
    rng = np.random.default_rng(0)
    stats = {
        "obs": normalizer.fit_limits(rng.uniform(0, 512, (50, 20))),
        "action": normalizer.fit_limits(rng.uniform(0, 512, (50, 2))),
    }
    policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
    params = policy.init(jax.random.PRNGKey(0), {"obs": jnp.zeros((1, 2, 20))})
    leaves, tree = jax.tree.flatten(params)  # every parameter off its init, GroupNorm's 1 / 0 included
    keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    params = jax.tree.unflatten(tree, [v + 0.1 * jax.random.normal(k, v.shape) for v, k in zip(leaves, keys)])
    obs = {"obs": rng.uniform(0, 512, (1, 2, 20)).astype(np.float32)}
    raw_key = np.array([0, 5], np.uint32)

    films, x_t = jax.jit(cuda_policy.make_prelude(policy))(params, obs, raw_key)
    widths = cuda_policy.film_widths(policy.net.denoiser)
    assert films.shape == (16, sum(widths.values())) and x_t.shape == (16, 2)
    got = cuda_policy.plan_sample(policy, jax.tree.map(np.asarray, params["denoiser"]), films, x_t)

    key = jax.random.wrap_key_data(jnp.asarray(raw_key), impl="threefry2x32")
    expected = np.asarray(policy.predict_action(params, obs, key, "ddim", 16)["action_pred"])[0]
    assert np.abs(expected - expected.mean(0)).max() > 1.0  # the actions vary over the horizon: a real check
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max())
