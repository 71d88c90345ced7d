"""DiffusionPolicy and the train step on tiny synthetic problems."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import pusht
from dp_jax import diffusion, normalizer, training
from dp_jax.policy import DiffusionPolicy

TO, TA, TP = 2, 8, 16


def _config(variant="smoke", backbone="unet"):
    c = pusht.get_config(variant)
    c.policy.backbone = backbone
    c.policy.transformer.n_layer = 2
    c.policy.transformer.n_emb = 32
    c.train.steps_per_call = 1
    return c


def _keypoint_policy(backbone="unet", config=None):
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 512, (100, 20)).astype(np.float32)
    act = rng.uniform(20, 500, (100, 2)).astype(np.float32)
    stats = {"obs": normalizer.fit_limits(obs), "action": normalizer.fit_limits(act)}
    policy = DiffusionPolicy.from_config(config or _config(backbone=backbone), stats, action_dim=2)
    example = {"obs": jnp.asarray(obs[:TO][None])}
    return policy, policy.init(jax.random.PRNGKey(0), example), act


@pytest.mark.parametrize("backbone", ["unet", "transformer"])
def test_predict_action_slice_units_and_purity(backbone):
    policy, params, act = _keypoint_policy(backbone)
    obs = {"obs": jax.random.uniform(jax.random.PRNGKey(1), (3, TO, 20), maxval=512.0)}
    predict = jax.jit(policy.predict_action)
    out = predict(params, obs, jax.random.PRNGKey(2))
    assert out["action_pred"].shape == (3, TP, 2) and out["action"].shape == (3, TA, 2)
    np.testing.assert_array_equal(out["action"], out["action_pred"][:, TO - 1 : TO - 1 + TA])
    # clip_sample keeps normalized samples in [-1, 1], i.e. inside the data's range in pixels.
    lo, hi = act.min(0), act.max(0)
    assert np.all(out["action_pred"] >= lo - 1e-3) and np.all(out["action_pred"] <= hi + 1e-3)
    # Pure: same key, same actions; vmap over keys equals separate calls.
    np.testing.assert_array_equal(out["action"], predict(params, obs, jax.random.PRNGKey(2))["action"])
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    batched = jax.vmap(lambda k: policy.predict_action(params, obs, k)["action"])(keys)
    for i in range(2):
        np.testing.assert_allclose(batched[i], predict(params, obs, keys[i])["action"], atol=1e-3)  # pixels


@pytest.mark.parametrize("sampler,steps", [("ddim", 4), ("ddpm", 100)])
def test_unet_sampling_with_films_hoisted_out_of_the_loop_matches_the_plain_loop(sampler, steps):
    """predict_action computes every step's FiLM before the sampler loop; the plain per-step denoiser call (films
    computed inside the loop from t and the condition) must give the same actions."""
    policy, params, _ = _keypoint_policy("unet")
    obs = {"obs": jax.random.uniform(jax.random.PRNGKey(1), (3, TO, 20), maxval=512.0)}
    key = jax.random.PRNGKey(2)
    got = jax.jit(lambda p, o, k: policy.predict_action(p, o, k, sampler, steps))(params, obs, key)

    def plain(p, o, k):
        cond = policy.net.apply({"params": p}, policy.normalize_obs(o), method=type(policy.net).encode)

        def denoise(x, t):
            return policy.net.apply({"params": p}, x, t, cond, method=type(policy.net).denoise)

        shape = (3, policy.horizon, policy.action_dim)
        x0 = diffusion.sample(denoise, policy.schedule, shape, k, method=sampler, num_inference_steps=steps)
        return normalizer.unnormalize(x0, policy.stats["action"])

    np.testing.assert_allclose(got["action_pred"], jax.jit(plain)(params, obs, key), atol=1e-3)  # pixels


def test_transformer_gets_condition_tokens_and_unet_a_flat_condition():
    for backbone, shape in (("unet", (3, TO * 20)), ("transformer", (3, TO, 20))):
        policy, params, _ = _keypoint_policy(backbone)
        obs = policy.normalize_obs({"obs": jnp.ones((3, TO, 20))})
        cond = policy.net.apply({"params": params}, obs, method=type(policy.net).encode)
        assert cond.shape == shape


def test_image_observations_are_cropped_and_scaled_to_unit_range():
    c = _config("smoke_image")
    c.policy.crop_shape = (32, 32)
    stats = {
        "agent_pos": normalizer.fit_limits(np.array([[0.0, 0.0], [512.0, 512.0]])),
        "action": normalizer.fit_limits(np.array([[0.0, 0.0], [512.0, 512.0]])),
    }
    policy = DiffusionPolicy.from_config(c, stats, action_dim=2)
    images = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, TO, 40, 40, 3)), jnp.uint8)
    obs = {"image": images, "agent_pos": jnp.full((2, TO, 2), 256.0)}
    centre = policy.normalize_obs(obs)
    assert centre["image"].shape == (2, TO, 32, 32, 3)
    np.testing.assert_allclose(centre["image"], images[:, :, 4:36, 4:36].astype(np.float32) / 127.5 - 1, atol=1e-6)
    np.testing.assert_allclose(centre["agent_pos"], 0.0, atol=1e-6)
    cropped = policy.normalize_obs(obs, crop_rng=jax.random.PRNGKey(0))["image"]
    assert cropped.shape == (2, TO, 32, 32, 3) and float(cropped.min()) >= -1 and float(cropped.max()) <= 1
    params = policy.init(jax.random.PRNGKey(0), obs)
    assert policy.predict_action(params, obs, jax.random.PRNGKey(1))["action"].shape == (2, TA, 2)


def _keypoint_train_data(n=64):
    rng = np.random.default_rng(1)
    arrays = {
        "obs": jnp.asarray(rng.uniform(0, 512, (n, 20)), jnp.float32),
        "action": jnp.asarray(rng.uniform(20, 500, (n, 2)), jnp.float32),
    }
    windows = jnp.asarray(np.clip(np.arange(n - TP)[:, None] + np.arange(TP), 0, n - 1), jnp.int32)
    return training.DeviceData(arrays=arrays, windows=windows), {"obs": arrays["obs"][None, :TO]}


def test_ema_follows_the_power_schedule_through_train_steps():
    policy, _, _ = _keypoint_policy()
    config = _config()
    data, example = _keypoint_train_data()
    optimizer = training.make_optimizer(config)
    mesh = training.make_mesh()
    # On the mesh from the start, as dp_jax.train places it: the step's output shardings, so it compiles once.
    state = training.replicate(
        training.create_train_state(policy, optimizer, jax.random.PRNGKey(0), example), mesh
    )
    step = training.make_train_step(policy, optimizer, config, mesh)

    state1, m1 = step(state, data)
    assert int(state1.step) == 1 and m1["loss"].shape == (1,) and np.isfinite(m1["loss"]).all()
    # decay(0) = 0: after the first update the EMA equals the parameters.
    for e, p in zip(jax.tree.leaves(state1.ema_params), jax.tree.leaves(state1.params)):
        np.testing.assert_array_equal(e, p)
    ema1 = jax.tree.map(np.asarray, state1.ema_params)
    state2, _ = step(state1, data)
    d = 1 - 2.0**-0.75
    for e2, e1, p2 in zip(
        jax.tree.leaves(state2.ema_params), jax.tree.leaves(ema1), jax.tree.leaves(state2.params)
    ):
        np.testing.assert_allclose(e2, d * e1 + (1 - d) * np.asarray(p2), rtol=1e-5, atol=1e-6)


def test_ema_every_n_steps_and_a_bf16_first_moment():
    small = _config()
    small.policy.unet.down_dims = (16, 32)  # two U-Net levels: 61 s instead of 72 s alone on the 2-core CPU
    policy, _, _ = _keypoint_policy(config=small)
    data, example = _keypoint_train_data()
    mesh = training.make_mesh()
    finals = {}
    params = {}  # the parameters after steps 2 and 4, from two calls of 2 steps with the EMA of every step
    for every, mu_dtype in ((1, "float32"), (2, "float32"), (2, "bfloat16")):
        config = _config()
        config.train.steps_per_call, config.ema.every, config.optim.mu_dtype = 4, every, mu_dtype
        optimizer = training.make_optimizer(config)
        state0 = training.create_train_state(policy, optimizer, jax.random.PRNGKey(0), example)
        state0 = training.replicate(state0, mesh)  # as the step's output is, so the step compiles once
        ema0 = jax.tree.map(np.asarray, state0.ema_params)  # the step-0 parameters (the state is donated)
        if every == 1:
            config.train.steps_per_call = 2
            state, step = state0, training.make_train_step(policy, optimizer, config, mesh)
            for k in (2, 4):
                state, _ = step(state, data)
                params[k] = jax.tree.map(np.asarray, state.params)
            finals["every1"] = state
            continue
        state, metrics = training.make_train_step(policy, optimizer, config, mesh)(state0, data)
        assert int(state.step) == 4 and metrics["loss"].shape == (4,)
        moments = [optax.tree_utils.tree_get(state.opt_state, name) for name in ("mu", "nu")]
        assert {x.dtype for x in jax.tree.leaves(moments[0])} == {jnp.dtype(mu_dtype)}
        assert {x.dtype for x in jax.tree.leaves(moments[1])} == {jnp.dtype(jnp.float32)}
        finals[mu_dtype] = state
    ref = finals["every1"]
    # every=2 leaves the parameters as they are (the EMA is not read by the update) ...
    for got, want in zip(jax.tree.leaves(finals["float32"].params), jax.tree.leaves(ref.params)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # ... and its EMA is two updates, after steps 2 and 4, with the decay of updates 2 and 4 squared.
    d2, d4 = ((1 - (1.0 + s) ** -0.75) ** 2 for s in (1, 3))
    ema2 = jax.tree.map(lambda e, p: d2 * e + (1 - d2) * p, ema0, params[2])
    ema4 = jax.tree.map(lambda e, p: d4 * e + (1 - d4) * p, ema2, params[4])
    for got, want in zip(jax.tree.leaves(finals["float32"].ema_params), jax.tree.leaves(ema4)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # A bf16 first moment changes the update by its rounding only (relative 2^-8 of each step's size).
    for got, want, start in zip(
        jax.tree.leaves(finals["bfloat16"].params), jax.tree.leaves(ref.params), jax.tree.leaves(ema0)
    ):
        np.testing.assert_allclose(got - start, want - start, rtol=0.05, atol=1e-6)
    config = _config()
    config.train.steps_per_call, config.ema.every = 4, 3
    with pytest.raises(ValueError, match=r"config.ema.every \(3\) must be >= 1 and divide"):
        training.make_train_step(policy, training.make_optimizer(config), config, mesh)


def test_ema_decay_values():
    steps = jnp.array([0, 1, 10, 1000, 10**9])
    got = training.ema_decay(steps, 0.75, 0.9999)
    want = np.clip(1 - (1 + np.array([0, 1, 10, 1000, 1e9])) ** -0.75, 0, 0.9999)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert float(got[-1]) == pytest.approx(0.9999)


def test_learning_rate_warms_up_linearly_then_decays_to_zero():
    c = _config()
    c.optim.learning_rate, c.optim.warmup_steps, c.train.num_steps = 1e-4, 10, 110
    lr = training.learning_rate_schedule(c)
    assert float(lr(0)) == 0.0
    assert float(lr(5)) == pytest.approx(5e-5)
    assert float(lr(10)) == pytest.approx(1e-4)
    assert float(lr(60)) == pytest.approx(5e-5, rel=1e-4)  # half-way through the cosine
    assert float(lr(110)) == pytest.approx(0.0, abs=1e-12)


def test_evaluation_without_a_video_encoder_keeps_its_results(tmp_path, monkeypatch, capsys):
    """With imageio-ffmpeg missing, evaluation warns once, writes no video and still writes results.json."""
    import importlib.util
    import json

    from dp_jax import evaluate

    policy, params, _ = _keypoint_policy()
    config = _config()
    config.eval.max_steps = 8
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "imageio_ffmpeg" else real_find_spec(name, *a),
    )
    result = evaluate.evaluate_policy(policy, params, config, tmp_path, num_episodes=1, video_episodes=1)
    assert "rollout video skipped: imageio-ffmpeg is not installed" in capsys.readouterr().err
    assert not (tmp_path / "rollouts.mp4").exists()
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["n_episodes"] == 1 and saved["mean_score"] == result["mean_score"]


def test_unknown_conv_impl_is_refused_naming_the_key():
    config = _config()
    config.policy.unet.conv_impl = "fft"
    stats = {"obs": normalizer.fit_limits(np.zeros((4, 20))), "action": normalizer.fit_limits(np.zeros((4, 2)))}
    with pytest.raises(ValueError, match=r"config.policy.unet.conv_impl='fft': expected one of im2col, shift_add"):
        DiffusionPolicy.from_config(config, stats, action_dim=2)
