"""Noise schedules, forward noising and the DDPM / DDIM samplers of Diffusion Policy.

The arithmetic follows the schedulers the Diffusion Policy reference uses (diffusers' ``DDPMScheduler`` with
``variance_type="fixed_small"`` and ``DDIMScheduler`` with ``eta=0``, ``set_alpha_to_one=True``), with epsilon
prediction, "leading" timestep spacing and ``steps_offset=0``.

Shapes: K train steps, N inference steps, B batch, T horizon, D action dim. Everything runs in float32.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

_MAX_BETA = 0.999  # iDDPM cap: keeps the last cosine beta below 1 so alphas stay positive.
_MIN_VARIANCE = 1e-20  # diffusers' clamp on the fixed_small posterior variance.


@flax.struct.dataclass
class NoiseSchedule:
    """Per-train-step noise levels; a pytree, so it can be passed through jit/vmap.

    Attributes:
      betas: (K,) float32, beta_i for i = 0..K-1.
      alphas_cumprod: (K,) float32, abar_i = prod_{j<=i} (1 - beta_j).
    """

    betas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_train_steps(self) -> int:
        """K, the number of train steps (static: read from the array shape)."""
        return self.betas.shape[0]


def _cosine_alpha_bar(s: np.ndarray) -> np.ndarray:
    """iDDPM cosine alpha_bar at fractional time s in [0, 1]."""
    return np.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def beta_schedule(name: str, num_train_steps: int) -> np.ndarray:
    """Betas of a named schedule.

    Args:
      name: "squaredcos_cap_v2" (iDDPM cosine, capped at 0.999) or "linear" (1e-4 to 0.02).
      num_train_steps: K >= 1.

    Returns:
      (K,) float64 betas.
    """
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")
    if name == "squaredcos_cap_v2":
        i = np.arange(num_train_steps, dtype=np.float64)
        ratio = _cosine_alpha_bar((i + 1) / num_train_steps) / _cosine_alpha_bar(i / num_train_steps)
        return np.minimum(1.0 - ratio, _MAX_BETA)
    if name == "linear":
        return np.linspace(1e-4, 0.02, num_train_steps, dtype=np.float64)
    raise ValueError(f"unknown beta schedule {name!r}; expected 'squaredcos_cap_v2' or 'linear'")


def make_schedule(name: str = "squaredcos_cap_v2", num_train_steps: int = 100) -> NoiseSchedule:
    """Builds a NoiseSchedule of K = num_train_steps steps.

    The cumulative product is taken in float64 and then cast, so abar is float32-accurate even at the tiny
    values near t = K-1.
    """
    betas = beta_schedule(name, num_train_steps)
    alphas_cumprod = np.cumprod(1.0 - betas)
    return NoiseSchedule(
        betas=jnp.asarray(betas, jnp.float32),
        alphas_cumprod=jnp.asarray(alphas_cumprod, jnp.float32),
    )


def _expand(v: jax.Array, ndim: int) -> jax.Array:
    """Appends singleton axes so a per-example v (shape t.shape) broadcasts over an array of rank ndim."""
    return v.reshape(v.shape + (1,) * (ndim - v.ndim))


def _abar(schedule: NoiseSchedule, t: jax.Array) -> jax.Array:
    """abar_t, with abar = 1 for t < 0 (the "before step 0" level of set_alpha_to_one)."""
    return jnp.where(t >= 0, schedule.alphas_cumprod[jnp.maximum(t, 0)], 1.0)


def add_noise(schedule: NoiseSchedule, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """Forward process q(x_t | x0): sqrt(abar_t) x0 + sqrt(1 - abar_t) noise.

    Args:
      schedule: the noise schedule.
      x0: (B, ...) clean samples.
      noise: (B, ...) standard normal noise, same shape as x0.
      t: (B,) int train steps in [0, K).

    Returns:
      (B, ...) float32 noised samples.
    """
    x0 = jnp.asarray(x0, jnp.float32)
    abar = _expand(schedule.alphas_cumprod[jnp.asarray(t)], x0.ndim)
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * jnp.asarray(noise, jnp.float32)


def inference_timesteps(num_train_steps: int, num_inference_steps: int) -> np.ndarray:
    """Descending "leading"-spaced timesteps: (arange(N) * (K // N))[::-1].

    Returns:
      (N,) int32; the step after t is t - K // N (negative after the last step).
    """
    if not 1 <= num_inference_steps <= num_train_steps:
        raise ValueError(f"num_inference_steps must be in [1, {num_train_steps}], got {num_inference_steps}")
    step_ratio = num_train_steps // num_inference_steps
    return (np.arange(num_inference_steps) * step_ratio)[::-1].astype(np.int32)


def _step_terms(schedule, eps, t, x_t, clip_sample):
    """Shared start of both samplers: float32 inputs, abar_t broadcast to x_t and the predicted x0."""
    x_t = jnp.asarray(x_t, jnp.float32)
    eps = jnp.asarray(eps, jnp.float32)
    abar_t = _expand(_abar(schedule, jnp.asarray(t)), x_t.ndim)
    x0_hat = (x_t - jnp.sqrt(1.0 - abar_t) * eps) / jnp.sqrt(abar_t)
    if clip_sample:
        x0_hat = jnp.clip(x0_hat, -1.0, 1.0)
    return x_t, eps, abar_t, x0_hat


def ddpm_step(
    schedule: NoiseSchedule,
    eps: jax.Array,
    t: jax.Array | int,
    prev_t: jax.Array | int,
    x_t: jax.Array,
    key: jax.Array,
    clip_sample: bool = True,
) -> jax.Array:
    """One ancestral DDPM step x_t -> x_{prev_t} with the fixed_small posterior variance.

    Args:
      schedule: the noise schedule.
      eps: (B, ...) predicted noise at step t.
      t: current train step, scalar or (B,) int.
      prev_t: next (smaller) train step, scalar or (B,) int; negative means "clean".
      x_t: (B, ...) current sample.
      key: PRNG key; the noise is jax.random.normal(key, x_t.shape, float32).
      clip_sample: clip the predicted x0 to [-1, 1].

    Returns:
      (B, ...) float32 x_{prev_t}; noise is added only where t > 0.
    """
    t = jnp.asarray(t)
    x_t, _, abar_t, x0_hat = _step_terms(schedule, eps, t, x_t, clip_sample)
    abar_prev = _expand(_abar(schedule, jnp.asarray(prev_t)), x_t.ndim)
    beta_prod_t = 1.0 - abar_t
    beta_prod_prev = 1.0 - abar_prev
    # Alpha/beta of the (possibly multi-train-step) jump t -> prev_t.
    current_alpha_t = abar_t / abar_prev
    current_beta_t = 1.0 - current_alpha_t
    mean = (jnp.sqrt(abar_prev) * current_beta_t / beta_prod_t) * x0_hat + (
        jnp.sqrt(current_alpha_t) * beta_prod_prev / beta_prod_t
    ) * x_t
    variance = jnp.maximum(beta_prod_prev / beta_prod_t * current_beta_t, _MIN_VARIANCE)
    z = jax.random.normal(key, x_t.shape, jnp.float32)
    return mean + jnp.where(_expand(t > 0, x_t.ndim), jnp.sqrt(variance) * z, 0.0)


def ddim_step(
    schedule: NoiseSchedule,
    eps: jax.Array,
    t: jax.Array | int,
    prev_t: jax.Array | int,
    x_t: jax.Array,
    clip_sample: bool = True,
) -> jax.Array:
    """One deterministic DDIM step (eta = 0) x_t -> x_{prev_t}.

    Args:
      schedule: the noise schedule.
      eps: (B, ...) predicted noise at step t; reused as-is for the direction term even when x0 is clipped.
      t: current train step, scalar or (B,) int.
      prev_t: next (smaller) train step, scalar or (B,) int; negative means abar_prev = 1.
      x_t: (B, ...) current sample.
      clip_sample: clip the predicted x0 to [-1, 1].

    Returns:
      (B, ...) float32 x_{prev_t}.
    """
    _, eps, _, x0_hat = _step_terms(schedule, eps, t, x_t, clip_sample)
    abar_prev = _expand(_abar(schedule, jnp.asarray(prev_t)), x0_hat.ndim)
    return jnp.sqrt(abar_prev) * x0_hat + jnp.sqrt(1.0 - abar_prev) * eps


def sample(
    denoise_fn: Callable[[jax.Array, jax.Array], jax.Array],
    schedule: NoiseSchedule,
    shape: tuple[int, ...],
    key: jax.Array,
    *,
    method: str = "ddpm",
    num_inference_steps: int | None = None,
    clip_sample: bool = True,
    unroll: int = 1,
    step_inputs_fn: Callable[[jax.Array], Any] | None = None,
) -> jax.Array:
    """Draws samples by denoising x_T ~ N(0, I) in one lax.scan over the inference timesteps.

    Args:
      denoise_fn: (x_t (B, T, D) float32, t (B,) int32) -> eps (B, T, D); closes over any conditioning. With
        step_inputs_fn, called as denoise_fn(x_t, t, step_input).
      schedule: the noise schedule (K train steps).
      shape: (B, T, D), static.
      key: PRNG key for x_T and, for DDPM, the per-step noise.
      method: "ddpm" or "ddim", static.
      num_inference_steps: N in [1, K], static; defaults to K.
      clip_sample: clip each predicted x0 to [-1, 1].
      unroll: denoising steps per loop iteration (lax.scan's unroll; N: no loop), static. Same results; a
        trade of compile time against per-iteration overhead at small batch.
      step_inputs_fn: None, or (N,) int32 timesteps in sampling order -> a pytree of (N, ...) arrays, called once
        before the loop; step i's rows go to denoise_fn (work that depends only on the step, done in one batch).

    Returns:
      (B, T, D) float32 samples x_0.
    """
    if method not in ("ddpm", "ddim"):
        raise ValueError(f"unknown sampling method {method!r}; expected 'ddpm' or 'ddim'")
    num_train_steps = schedule.num_train_steps
    n = num_train_steps if num_inference_steps is None else num_inference_steps
    timesteps = inference_timesteps(num_train_steps, n)
    prev_timesteps = timesteps - num_train_steps // n
    init_key, steps_key = jax.random.split(key)
    x_T = jax.random.normal(init_key, shape, jnp.float32)

    def body(x_t, step):
        t, prev_t, step_key, step_input = step
        t_batch = jnp.full((shape[0],), t, jnp.int32)
        eps = denoise_fn(x_t, t_batch) if step_inputs_fn is None else denoise_fn(x_t, t_batch, step_input)
        if method == "ddpm":
            x_prev = ddpm_step(schedule, eps, t, prev_t, x_t, step_key, clip_sample)
        else:
            x_prev = ddim_step(schedule, eps, t, prev_t, x_t, clip_sample)
        return x_prev, None

    step_inputs = None if step_inputs_fn is None else step_inputs_fn(jnp.asarray(timesteps, jnp.int32))
    steps = (jnp.asarray(timesteps), jnp.asarray(prev_timesteps), jax.random.split(steps_key, n), step_inputs)
    x0, _ = jax.lax.scan(body, x_T, steps, unroll=unroll)
    return x0
