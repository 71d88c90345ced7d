"""dp_jax.export's kernel prelude (observation features, every DDIM step's FiLM, x_T), then dp_jax.unet_kernels'
plan steps and the ddim_update formula, in float64 NumPy: the policy's own predict_action."""

import jax
import numpy as np
import pytest

from configs import pusht
from dp_jax import normalizer
from dp_jax.export import film_widths, make_prelude, unet_kernel_manifest
from dp_jax.policy import DiffusionPolicy
from dp_jax.unet_kernels import ROWS, run_plan, unet_plan


def test_prelude_then_plan_steps_is_predict_action(smoke_unet_policy):
    policy, params, rng = smoke_unet_policy()  # a (32, 64, 128) U-Net over Tp = 16, low-dim observations
    obs = {"obs": rng.uniform(0, 512, (1, 2, 20)).astype(np.float32)}
    key_data = np.array([0, 5], np.uint32)

    films, x = jax.jit(make_prelude(policy, 16))(params, obs, key_data)
    widths = film_widths(policy.net.denoiser)
    assert films.shape == (16, sum(widths.values())) and x.shape == (16, 2)
    spec = unet_kernel_manifest(policy, "ddim", 16)
    plan = unet_plan(tuple(spec["down_dims"]), 2, ROWS, spec["kernel_size"])
    bounds = np.cumsum([0, *spec["film_widths"].values()])
    x = np.asarray(x, np.float64)
    for i, c in enumerate(spec["ddim_coefficients"]):
        step_films = {n: np.asarray(films[i, a:b], np.float64) for n, a, b in zip(widths, bounds[:-1], bounds[1:])}
        eps = run_plan(plan, jax.tree.map(np.asarray, params["denoiser"]), step_films, x)["final_conv/out"]
        x0 = (x - c[1] * eps) * c[0]
        x = c[2] * (np.clip(x0, -1, 1) if c[4] else x0) + c[3] * eps
    got = (x - np.asarray(spec["action_offset"])) / np.asarray(spec["action_scale"])

    expected = policy.predict_action(params, obs, jax.random.wrap_key_data(key_data), "ddim", 16)["action_pred"]
    expected = np.asarray(expected)[0]
    assert np.abs(expected - expected.mean(0)).max() > 1.0  # the actions vary over the horizon: a real check
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max())


def test_unet_kernel_manifest_refuses_what_the_kernels_cannot_run():
    config = pusht.get_config("smoke")
    stats = {
        k: normalizer.fit_limits(np.random.default_rng(0).normal(size=(8, d)))
        for k, d in (("obs", 20), ("action", 2))
    }
    policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
    with pytest.raises(ValueError, match="the kernels' loop is DDIM's; got --sampler=ddpm"):
        unet_kernel_manifest(policy, "ddpm", 16)
    config.horizon = 8
    with pytest.raises(ValueError, match="the kernels take horizon 16"):
        unet_kernel_manifest(DiffusionPolicy.from_config(config, stats, action_dim=2), "ddim", 16)
