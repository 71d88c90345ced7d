"""Tests of dp_jax.diffusion against independent float64 formulas and a problem with a known answer."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dp_jax import diffusion

K = 100


def _cosine_abar_reference(s):
    return np.cos(np.pi / 2 * (s + 0.008) / 1.008) ** 2


# ---------------------------------------------------------------------------------------------------------
# 1. Schedules


def test_cosine_schedule_matches_closed_form_and_cap_binds_only_at_last_step():
    i = np.arange(K, dtype=np.float64)
    raw = 1.0 - _cosine_abar_reference((i + 1) / K) / _cosine_abar_reference(i / K)
    # Raw beta of the last step is 1 (alpha_bar(1) = cos(pi/2)^2 ~ 0): the 0.999 cap binds there and only there.
    assert raw[-1] > 0.999 and np.all(raw[:-1] < 0.999)
    expected = np.minimum(raw, 0.999)

    betas = diffusion.beta_schedule("squaredcos_cap_v2", K)
    assert betas.dtype == np.float64 and betas.shape == (K,)
    np.testing.assert_allclose(betas, expected, rtol=1e-12, atol=0)
    assert betas[-1] == 0.999

    sched = diffusion.make_schedule("squaredcos_cap_v2", K)
    assert sched.num_train_steps == K
    assert sched.betas.dtype == jnp.float32 and sched.alphas_cumprod.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(sched.betas), expected, rtol=1e-6)
    abar = np.cumprod(1.0 - expected)
    np.testing.assert_allclose(np.asarray(sched.alphas_cumprod), abar, rtol=1e-5)
    # Before the cap, abar telescopes to alpha_bar(s) / alpha_bar(0); the cap then scales the last one by 1e-3.
    np.testing.assert_allclose(
        abar[:-1], _cosine_abar_reference((i[:-1] + 1) / K) / _cosine_abar_reference(0), rtol=1e-9
    )
    np.testing.assert_allclose(abar[-1], abar[-2] * 1e-3, rtol=1e-12)


def test_linear_schedule_and_default():
    betas = diffusion.beta_schedule("linear", K)
    assert betas[0] == 1e-4 and betas[-1] == 0.02
    np.testing.assert_allclose(np.diff(betas), (0.02 - 1e-4) / (K - 1), rtol=1e-9)
    sched = diffusion.make_schedule("linear", 7)
    assert sched.num_train_steps == 7
    np.testing.assert_allclose(
        np.asarray(sched.alphas_cumprod), np.cumprod(1.0 - np.linspace(1e-4, 0.02, 7)), rtol=1e-6
    )
    default = diffusion.make_schedule()
    np.testing.assert_array_equal(
        np.asarray(default.betas), np.float32(diffusion.beta_schedule("squaredcos_cap_v2", 100))
    )


def test_unknown_schedule_raises_with_name():
    with pytest.raises(ValueError, match="sigmoid"):
        diffusion.beta_schedule("sigmoid", K)
    with pytest.raises(ValueError, match="sigmoid"):
        diffusion.make_schedule("sigmoid")


# ---------------------------------------------------------------------------------------------------------
# 2. add_noise and inference timesteps


def test_add_noise_matches_formula():
    sched = diffusion.make_schedule()
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (5, 4, 3))
    noise = rng.standard_normal((5, 4, 3))
    t = np.array([0, 17, 50, 98, 99])
    abar = np.cumprod(1.0 - diffusion.beta_schedule("squaredcos_cap_v2", K))[t][:, None, None]
    expected = np.sqrt(abar) * x0 + np.sqrt(1 - abar) * noise
    got = diffusion.add_noise(sched, x0, noise, jnp.asarray(t, jnp.int32))
    assert got.dtype == jnp.float32 and got.shape == x0.shape
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "n, expected",
    [
        (100, np.arange(100)[::-1]),
        (16, np.array([90, 84, 78, 72, 66, 60, 54, 48, 42, 36, 30, 24, 18, 12, 6, 0])),
        (10, np.array([90, 80, 70, 60, 50, 40, 30, 20, 10, 0])),
    ],
)
def test_inference_timesteps(n, expected):
    got = diffusion.inference_timesteps(100, n)
    assert got.dtype == np.int32 and got.shape == (n,)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("n", [0, -3, 101])
def test_inference_timesteps_rejects_bad_counts(n):
    with pytest.raises(ValueError):
        diffusion.inference_timesteps(100, n)


# ---------------------------------------------------------------------------------------------------------
# 3. Single steps against float64 numpy

# (t, prev_t) pairs: a full-resolution step, a 10-step jump, a 6-step jump, and last steps landing below 0.
_STEP_CASES = [(57, 56), (90, 80), (6, 0), (0, -1), (5, -5)]


def _abar64(t):
    abar = np.cumprod(1.0 - diffusion.beta_schedule("squaredcos_cap_v2", K))
    return np.where(t >= 0, abar[np.maximum(t, 0)], 1.0)


def _x0_hat64(x_t, eps, abar_t, clip):
    x0 = (x_t - np.sqrt(1 - abar_t) * eps) / np.sqrt(abar_t)
    return np.clip(x0, -1, 1) if clip else x0


def _ddpm64(x_t, eps, t, prev_t, z, clip):
    t, prev_t = np.asarray(t), np.asarray(prev_t)
    a_t = _abar64(t).reshape(t.shape + (1, 1))
    a_p = _abar64(prev_t).reshape(prev_t.shape + (1, 1))
    x0 = _x0_hat64(x_t, eps, a_t, clip)
    cur_alpha = a_t / a_p
    cur_beta = 1 - cur_alpha
    mean = np.sqrt(a_p) * cur_beta / (1 - a_t) * x0 + np.sqrt(cur_alpha) * (1 - a_p) / (1 - a_t) * x_t
    var = np.maximum((1 - a_p) / (1 - a_t) * cur_beta, 1e-20)
    return mean + np.where((t > 0).reshape(t.shape + (1, 1)), np.sqrt(var) * z, 0.0)


def _ddim64(x_t, eps, t, prev_t, clip):
    t, prev_t = np.asarray(t), np.asarray(prev_t)
    a_t = _abar64(t).reshape(t.shape + (1, 1))
    a_p = _abar64(prev_t).reshape(prev_t.shape + (1, 1))
    return np.sqrt(a_p) * _x0_hat64(x_t, eps, a_t, clip) + np.sqrt(1 - a_p) * eps


def _step_inputs(seed):
    rng = np.random.default_rng(seed)
    # Wide x_t and eps so the predicted x0 leaves [-1, 1] for some entries and clipping matters.
    return rng.normal(0, 1.5, (6, 4, 2)).astype(np.float32), rng.normal(0, 1.0, (6, 4, 2)).astype(np.float32)


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("t, prev_t", _STEP_CASES)
def test_ddpm_step_matches_numpy(t, prev_t, clip):
    sched = diffusion.make_schedule()
    x_t, eps = _step_inputs(t + 1000)
    key = jax.random.key(t)
    z = np.asarray(jax.random.normal(key, x_t.shape, jnp.float32), np.float64)  # the documented noise draw
    got = diffusion.ddpm_step(sched, eps, t, prev_t, x_t, key, clip_sample=clip)
    assert got.dtype == jnp.float32
    expected = _ddpm64(x_t.astype(np.float64), eps.astype(np.float64), t, prev_t, z, clip)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=2e-4, atol=2e-4)
    if clip:
        a_t = _abar64(np.asarray(t))
        assert np.any(np.abs((x_t - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)) > 1)  # clipping was exercised


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("t, prev_t", _STEP_CASES)
def test_ddim_step_matches_numpy(t, prev_t, clip):
    sched = diffusion.make_schedule()
    x_t, eps = _step_inputs(t + 2000)
    got = diffusion.ddim_step(sched, jnp.asarray(eps), jnp.int32(t), jnp.int32(prev_t), x_t, clip_sample=clip)
    assert got.dtype == jnp.float32
    expected = _ddim64(x_t.astype(np.float64), eps.astype(np.float64), t, prev_t, clip)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=2e-4, atol=2e-4)


def test_steps_accept_per_example_timesteps():
    sched = diffusion.make_schedule()
    x_t, eps = _step_inputs(7)
    t = np.array([0, 5, 57, 90, 6, 99])
    prev_t = np.array([-1, -5, 56, 80, 0, 98])
    key = jax.random.key(3)
    z = np.asarray(jax.random.normal(key, x_t.shape, jnp.float32), np.float64)
    got = diffusion.ddpm_step(sched, eps, jnp.asarray(t), jnp.asarray(prev_t), x_t, key)
    np.testing.assert_allclose(np.asarray(got), _ddpm64(x_t, eps, t, prev_t, z, True), rtol=2e-4, atol=2e-4)
    got = diffusion.ddim_step(sched, eps, jnp.asarray(t), jnp.asarray(prev_t), x_t)
    np.testing.assert_allclose(np.asarray(got), _ddim64(x_t, eps, t, prev_t, True), rtol=2e-4, atol=2e-4)


# ---------------------------------------------------------------------------------------------------------
# 4. Samplers on a 1-D two-mode Gaussian mixture with the exact noised epsilon

MODES = jnp.array([-0.5, 0.5])
WEIGHTS = jnp.array([0.3, 0.7])
STD = 0.05
NUM_SAMPLES = 4000


def _mixture_eps(schedule, modes=MODES, weights=WEIGHTS):
    """Exact eps*(x_t, t) = -sqrt(1 - abar_t) * grad log p_t(x_t) of the noised mixture."""

    def eps_fn(x_t, t):
        abar = schedule.alphas_cumprod[t][:, None, None, None]  # (B, 1, 1, 1), the last axis indexes modes
        mean = jnp.sqrt(abar) * modes
        var = abar * STD**2 + 1 - abar
        x = x_t[..., None]
        log_resp = jax.nn.log_softmax(jnp.log(weights) - 0.5 * (x - mean) ** 2 / var, axis=-1)
        score = jnp.sum(jnp.exp(log_resp) * -(x - mean) / var, axis=-1)
        return -jnp.sqrt(1 - abar[..., 0]) * score

    return eps_fn


def _gaussian_sampler_moments(method, n, mu, s=STD):
    """Exact mean and std of the sampler's output for data N(mu, s^2) and the exact eps, in float64.

    With one Gaussian mode eps*, x0_hat and both steps are affine in x_t, so mean and variance propagate in
    closed form from x_T ~ N(0, 1) (clipping never binds: x0_hat = E[x0 | x_t] stays near mu).
    """
    abar_all = np.cumprod(1.0 - diffusion.beta_schedule("squaredcos_cap_v2", K))
    ratio = K // n
    m, var_x = 0.0, 1.0
    for t in (np.arange(n) * ratio)[::-1]:
        a = abar_all[t]
        a_prev = abar_all[t - ratio] if t >= ratio else 1.0
        v = a * s**2 + 1 - a
        e1, e0 = np.sqrt(1 - a) / v, -np.sqrt(1 - a) * np.sqrt(a) * mu / v  # eps = e1 x + e0
        c1, c0 = (1 - np.sqrt(1 - a) * e1) / np.sqrt(a), -np.sqrt(1 - a) * e0 / np.sqrt(a)  # x0_hat = c1 x + c0
        if method == "ddpm":
            alpha, beta = a / a_prev, 1 - a / a_prev
            p, q = np.sqrt(a_prev) * beta / (1 - a), np.sqrt(alpha) * (1 - a_prev) / (1 - a)
            gain, offset = p * c1 + q, p * c0
            noise_var = (1 - a_prev) / (1 - a) * beta if t > 0 else 0.0
        else:
            gain = np.sqrt(a_prev) * c1 + np.sqrt(1 - a_prev) * e1
            offset = np.sqrt(a_prev) * c0 + np.sqrt(1 - a_prev) * e0
            noise_var = 0.0
        m, var_x = gain * m + offset, gain**2 * var_x + noise_var
    return m, np.sqrt(var_x)


@functools.cache
def _sampled(method, n, modes=tuple(MODES.tolist()), weights=tuple(WEIGHTS.tolist())):
    sched = diffusion.make_schedule()
    eps_fn = _mixture_eps(sched, jnp.asarray(modes), jnp.asarray(weights))
    run = jax.jit(
        functools.partial(
            diffusion.sample, eps_fn, sched, (NUM_SAMPLES, 1, 1), method=method, num_inference_steps=n
        )
    )
    return np.asarray(run(jax.random.key(0))).ravel()


# Observed near-mode fractions are 1.0, 0.993 and 0.965: coarse DDIM leaves a few samples between modes.
@pytest.mark.parametrize("method, n, min_near", [("ddpm", 100, 0.99), ("ddim", 16, 0.98), ("ddim", 10, 0.95)])
def test_sampler_recovers_mixture_modes_and_weights(method, n, min_near):
    x = _sampled(method, n)
    assert np.all(np.isfinite(x))
    dist = np.abs(x[:, None] - np.asarray(MODES)[None, :]).min(axis=1)
    assert np.mean(dist < 4 * STD) > min_near
    positive = np.mean(x > 0)
    # Binomial std of the fraction is sqrt(0.21 / 4000) ~ 0.007.
    assert abs(positive - 0.7) < 0.03, positive


def test_ddpm_mixture_per_mode_spread():
    x = _sampled("ddpm", 100)
    for mode in (-0.5, 0.5):
        # Modes are 20 std apart, so each behaves nearly like a lone Gaussian once they separate.
        _, std = _gaussian_sampler_moments("ddpm", 100, mode)
        near = x[np.abs(x - mode) < 4 * STD]
        assert abs(near.mean() - mode) < 0.01
        assert abs(near.std() / std - 1) < 0.1, (mode, near.std(), std)
        # Sanity on the reference: fixed_small DDPM is a bit under-dispersed, but the spread is the data's scale.
        assert 0.7 * STD < std < STD


@pytest.mark.parametrize("method, n", [("ddpm", 100), ("ddpm", 10), ("ddim", 16), ("ddim", 10)])
def test_sampler_matches_exact_gaussian_moments(method, n):
    mu = 0.3
    x = _sampled(method, n, modes=(mu,), weights=(1.0,))
    mean, std = _gaussian_sampler_moments(method, n, mu)
    # Sampling error of the std is ~1/sqrt(2 * 4000) ~ 1.1%, of the mean ~0.001 at these spreads.
    assert abs(x.mean() - mean) < 0.005, (x.mean(), mean)
    assert abs(x.std() / std - 1) < 0.05, (x.std(), std)


def test_ddim_is_deterministic_and_ddpm_uses_key():
    sched = diffusion.make_schedule()
    eps_fn = _mixture_eps(sched)
    shape = (8, 1, 1)
    key = jax.random.key(1)
    a = diffusion.sample(eps_fn, sched, shape, key, method="ddpm", num_inference_steps=10)
    b = diffusion.sample(eps_fn, sched, shape, jax.random.key(2), method="ddpm", num_inference_steps=10)
    assert not np.allclose(np.asarray(a), np.asarray(b))
    # DDIM depends on the key only through x_T: the same x_T as DDPM's with this key.
    init_key, _ = jax.random.split(key)
    x_T = jax.random.normal(init_key, shape, jnp.float32)
    x = x_T
    for t in diffusion.inference_timesteps(K, 10):
        x = diffusion.ddim_step(sched, eps_fn(x, jnp.full((8,), t, jnp.int32)), t, t - 10, x)
    got = diffusion.sample(eps_fn, sched, shape, key, method="ddim", num_inference_steps=10)
    np.testing.assert_allclose(np.asarray(got), np.asarray(x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("method", ["ddpm", "ddim"])
def test_sample_jit_and_vmap_match_unbatched(method):
    sched = diffusion.make_schedule()
    eps_fn = _mixture_eps(sched)
    shape = (3, 2, 1)
    keys = jax.random.split(jax.random.key(5), 4)
    fn = functools.partial(diffusion.sample, eps_fn, sched, shape, method=method, num_inference_steps=16)
    eager = np.stack([np.asarray(fn(k)) for k in keys])
    jitted = np.stack([np.asarray(jax.jit(fn)(k)) for k in keys])
    vmapped = np.asarray(jax.jit(jax.vmap(fn))(keys))
    assert vmapped.shape == (4,) + shape
    np.testing.assert_allclose(jitted, eager, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(vmapped, eager, rtol=1e-5, atol=1e-5)
    for unroll in (4, 16):  # 4 steps per loop iteration, or no loop: the same samples
        unrolled = np.asarray(jax.jit(jax.vmap(functools.partial(fn, unroll=unroll)))(keys))
        np.testing.assert_allclose(unrolled, vmapped, rtol=1e-5, atol=1e-6, err_msg=f"unroll={unroll}")


def test_sample_schedule_is_a_traced_argument():
    # The schedule is a pytree: passing it through jit (not closing over it) must work and give the same answer.
    sched = diffusion.make_schedule()
    shape = (2, 3, 2)

    def run(s, key):
        return diffusion.sample(lambda x, t: 0.1 * x, s, shape, key, method="ddim", num_inference_steps=10)

    key = jax.random.key(0)
    np.testing.assert_allclose(
        np.asarray(jax.jit(run)(sched, key)), np.asarray(run(sched, key)), rtol=1e-5, atol=1e-6
    )


def test_sample_rejects_unknown_method():
    sched = diffusion.make_schedule()
    with pytest.raises(ValueError, match="euler"):
        diffusion.sample(lambda x, t: x, sched, (1, 1, 1), jax.random.key(0), method="euler")
    with pytest.raises(ValueError):
        diffusion.sample(lambda x, t: x, sched, (1, 1, 1), jax.random.key(0), num_inference_steps=101)
