"""The two-view image CNN policy that the inference figures (#5, #6) are about, with no weights yet: the robomimic
image CNN of configs/square.py:image (two ResNet-18 views, eef pose + gripper, the 512/1024/2048 U-Net, 10-dim
actions), and fresh weights and observations for it. Shared by infer_latency.py and call_timeline.py (which time
it) and gpu_kernel_count.py (which counts its kernels), and p50_ms, the timelines' timer; it defines no flags, so
each can import it."""

from __future__ import annotations

import time

import jax
import numpy as np

from configs import square
from dp_jax import normalizer
from dp_jax.policy import DiffusionPolicy

CROPS = {(96, 96): (84, 84), (240, 320): (216, 288), (84, 84): (76, 76)}  # camera size -> center crop
LOWDIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
ACTION_DIM = 10


def two_view_policy(
    size: tuple[int, int],
    dtype: str,
    conv_impl: str = "im2col",
    norm_impl: str | None = None,
    encoder_norm_impl: str | None = None,
    encoder_conv_impl: str | None = None,
):
    """(policy, obs_spec {key: (shape, dtype name)} in policy.obs_keys order, To) for two views of ``size`` (H, W),
    the U-Net's ``conv_impl`` and ``norm_impl`` and the ResNets' ``encoder_norm_impl`` and ``encoder_conv_impl``
    (None: the config's); normalizer statistics are arbitrary (latency does not depend on them)."""
    config = square.get_config("image")
    config.policy.crop_shape = CROPS[size]
    config.policy.compute_dtype = dtype
    config.policy.unet.conv_impl = conv_impl
    config.policy.unet.norm_impl = norm_impl or config.policy.unet.norm_impl
    config.policy.encoder_norm_impl = encoder_norm_impl or config.policy.encoder_norm_impl
    config.policy.encoder_conv_impl = encoder_conv_impl or config.policy.encoder_conv_impl
    rng = np.random.default_rng(0)
    stats = {k: normalizer.fit_limits(rng.normal(size=(64, d))) for k, d in LOWDIM.items()}
    stats["action"] = normalizer.fit_limits(rng.normal(size=(64, ACTION_DIM)))
    policy = DiffusionPolicy.from_config(config, stats, ACTION_DIM)
    obs_spec = {k: ((*size, 3), "uint8") for k in config.policy.image_keys}
    obs_spec.update({k: ((d,), "float32") for k, d in LOWDIM.items()})
    return policy, {k: obs_spec[k] for k in policy.obs_keys}, config.n_obs_steps


def make_policy(
    size: tuple[int, int], dtype: str, conv_impl: str, norm_impl: str, encoder_conv_impl: str = "im2col"
):
    """(policy, params, obs_spec, To) for two views of ``size`` with fresh weights."""
    policy, obs_spec, n_obs_steps = two_view_policy(size, dtype, conv_impl, norm_impl, None, encoder_conv_impl)
    example = {k: np.zeros((1, n_obs_steps, *s), d) for k, (s, d) in obs_spec.items()}
    params = jax.jit(policy.init)(jax.random.PRNGKey(0), example)
    return policy, params, obs_spec, n_obs_steps


def random_obs(obs_spec: dict, batch: int, n_obs_steps: int, rng) -> dict:
    """{key: (batch, To, *shape)} observations of obs_spec's dtypes: uniform uint8 images, normal float state."""
    return {
        k: (
            rng.integers(0, 256, (batch, n_obs_steps, *s))
            if d == "uint8"
            else rng.normal(size=(batch, n_obs_steps, *s))
        ).astype(d)
        for k, (s, d) in obs_spec.items()
    }


def p50_ms(fn, calls: int) -> float:
    """Median wall-clock ms of fn() over `calls` calls, after 5 warm-up calls."""
    for _ in range(5):
        fn()
    ms = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn()
        ms[i] = (time.perf_counter() - t0) * 1e3
    return float(np.median(ms))
