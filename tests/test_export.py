"""Exported policies: same actions as the in-process policy in a fresh process without model code; bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import pusht
from dp_jax.export import export_policy, write_artifact
from dp_jax.models.unet1d import Conv1d, ConvTranspose1d, int8_conv_kernels
from dp_jax.runtime import ArtifactError, ExportedPolicy

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, write_untrained_checkpoint):
    """A checkpoint of an untrained smoke policy (training is not what this tests)."""
    return write_untrained_checkpoint(tmp_path_factory.mktemp("run"), pusht.get_config("smoke"), steps=(7,))


@pytest.fixture(scope="module")
def workdir_bf16(tmp_path_factory, write_untrained_checkpoint):
    config = pusht.get_config("smoke")
    config.policy.compute_dtype = "bfloat16"
    return write_untrained_checkpoint(tmp_path_factory.mktemp("run_bf16"), config, steps=(7,))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_exported_policy_matches_in_process_bitwise_without_model_code(dtype, request, tmp_path):
    """bfloat16: the function takes its kernels in bf16 (cast once at load instead of at every denoising step)."""
    workdir = request.getfixturevalue("workdir" if dtype == "float32" else "workdir_bf16")
    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu", "cuda"))
    in_dtypes = {str(a.dtype) for a in ExportedPolicy(out)._fn.in_avals}
    assert in_dtypes == ({"float32", "uint32"} if dtype == "float32" else {"float32", "bfloat16", "uint32"})
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["observations"] == {"obs": {"shape": [20], "dtype": "float32"}}
    assert manifest["n_action_steps"] == 8 and manifest["platforms"] == ["cpu", "cuda"]

    obs = {"obs": np.random.default_rng(1).uniform(0, 512, (3, 2, 20)).astype(np.float32)}
    key_data = np.array([0, 42], np.uint32)
    np.savez(tmp_path / "obs.npz", **obs)
    script = f"""
import sys, numpy as np
from dp_jax.runtime import ExportedPolicy
p = ExportedPolicy({str(out)!r})
obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
np.save({str(tmp_path / "actions.npy")!r}, p(obs, np.array([0, 42], np.uint32)))
assert not any(m.split('.')[0] in ('flax', 'optax', 'orbax') or m in ('dp_jax.policy', 'dp_jax.models')
               for m in sys.modules), 'model code was imported'
"""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run(
        [sys.executable, "-c", script], check=False, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-2000:]
    exported_actions = np.load(tmp_path / "actions.npy")

    from dp_jax.evaluate import load_policy

    policy, params, _, _ = load_policy(workdir)
    want = jax.jit(policy.predict_action)(params, obs, jax.random.wrap_key_data(key_data))["action"]
    assert exported_actions.shape == (3, 8, 2)
    np.testing.assert_array_equal(exported_actions, np.asarray(want))


def test_runtime_compiles_once_per_batch_size_and_places_the_weights_once(workdir, tmp_path):
    """The weights go to the device in the layouts the compiled call takes (on a GPU, cuDNN's kernel order), once per
    layout set; a second batch size compiles again but reuses them, and the actions do not depend on the batch."""
    policy = ExportedPolicy(export_policy(workdir, tmp_path / "policy", platforms=("cpu",)))
    obs = {"obs": np.random.default_rng(2).uniform(0, 512, (3, 2, 20)).astype(np.float32)}
    key_data = np.array([0, 7], np.uint32)
    three = policy(obs, key_data)
    one = policy({"obs": obs["obs"][:1]}, key_data)
    policy(obs, key_data)
    assert len(policy._executables) == 2 and len(policy._placements) == 1
    (compiled, weights), _ = policy._executables.values()
    assert [w.format for w in weights] == list(compiled.input_formats[0][0])
    np.testing.assert_allclose(one[0], three[0], rtol=1e-5, atol=1e-5)


def test_runtime_packed_weights_give_the_same_actions_from_fewer_arguments(workdir, tmp_path):
    """pack="vectors" passes every weight of at most one dimension inside one flat buffer per dtype, "all" every
    weight; the call slices them back out, so the actions are bitwise those of the plain call, from fewer arrays."""
    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu",))
    plain = ExportedPolicy(out)
    obs = {"obs": np.random.default_rng(3).uniform(0, 512, (2, 2, 20)).astype(np.float32)}
    key_data = np.array([1, 9], np.uint32)
    actions = plain(obs, key_data)
    n_vectors = sum(w.ndim <= 1 for w in plain._weights)
    for pack, n_others in (("vectors", len(plain._weights) - n_vectors), ("all", 0)):
        packed = ExportedPolicy(out, pack=pack)
        np.testing.assert_array_equal(packed(obs, key_data), actions)
        ((_, (others, flats)),) = packed._executables.values()
        assert 0 < n_vectors < len(plain._weights) and len(others) == n_others
        assert sum(f.size for f in flats.values()) == sum(w.size for w in plain._weights) - sum(
            w.size for w in others
        )
        assert {str(w.dtype) for w in plain._weights} >= set(flats)
    with pytest.raises(ArtifactError, match="pack 'some': expected one of none, vectors, all"):
        ExportedPolicy(out, pack="some")


def test_image_policy_exports_im2col_resnets_that_act_like_the_trained_convolutions(tmp_path):
    """write_artifact's default runs the ResNets' convolutions as matrix products (encoder_conv_impl "im2col"; the
    same parameters): its actions equal the in-process im2col policy's bitwise and the convolution-op policy's
    (how it trained) to float32 rounding; "xla" and None keep convolution ops; the function and the manifest say
    which. One uint8 buffer for the uint8 images, float32 state and key (obs_transfer "buffer", the default) gives
    the same actions as one transfer per array."""
    from dp_jax import normalizer
    from dp_jax.policy import DiffusionPolicy

    config = pusht.get_config("smoke_image")
    config.policy.crop_shape = (28, 28)
    stats = {k: normalizer.fit_limits(np.array([[0.0, 0.0], [512.0, 512.0]])) for k in ("agent_pos", "action")}
    policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
    rng = np.random.default_rng(3)
    obs = {
        "image": rng.integers(0, 256, (2, 2, 32, 32, 3)).astype(np.uint8),
        "agent_pos": rng.uniform(0, 512, (2, 2, 2)).astype(np.float32),
    }
    params = policy.init(jax.random.PRNGKey(0), obs)
    spec = {"image": ((32, 32, 3), "uint8"), "agent_pos": ((2,), "float32")}
    key_data = np.array([0, 9], np.uint32)
    act = lambda p: jax.jit(p.predict_action)(params, obs, jax.random.wrap_key_data(key_data))["action"]
    config.policy.encoder_conv_impl = "im2col"
    im2col_policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
    actions = {}
    for impl in ("im2col", "xla", None):
        out = write_artifact(policy, params, "pusht", spec, tmp_path / str(impl), platforms=("cpu",),
                             encoder_conv_impl=impl)  # fmt: skip
        assert json.loads((out / "manifest.json").read_text())["encoder_conv_impl"] == (impl or "xla")
        exported = ExportedPolicy(out)
        assert ("stablehlo.convolution" in exported._fn.mlir_module()) == (impl != "im2col")
        actions[impl] = exported(obs, key_data)
        np.testing.assert_array_equal(ExportedPolicy(out, obs_transfer="arrays")(obs, key_data), actions[impl])
    np.testing.assert_array_equal(actions["im2col"], np.asarray(act(im2col_policy)))
    np.testing.assert_array_equal(actions["xla"], np.asarray(act(policy)))
    np.testing.assert_array_equal(actions[None], actions["xla"])
    np.testing.assert_allclose(actions["im2col"], actions["xla"], atol=1e-3)
    assert np.abs(actions["xla"]).max() > 1  # actions in pixels, not a degenerate all-zero policy
    with pytest.raises(ValueError, match="encoder_conv_impl 'fft': expected one of xla, im2col"):
        write_artifact(
            policy, params, "pusht", spec, tmp_path / "fft", platforms=("cpu",), encoder_conv_impl="fft"
        )
    assert not (tmp_path / "fft").exists()


def test_runtime_obs_transfers_and_host_output_give_the_same_actions(workdir, tmp_path):
    """obs_transfer "buffer" (the default) sends the observations and key as one uint8 buffer that the call
    bit-casts back, "pinned_buffer" puts it in pinned host memory for the call to copy, and host_output=True (the
    default) has the call write the actions into pinned host memory: the actions are bitwise those of one transfer
    per array and a device-memory result at every batch size (one executable each, taking the weights and one
    (B * To * 20 * 4 + 8,) buffer), with a weight pack too, and bad observations and settings are refused
    ("fixed_buffer" is the CUDA-kernel backend's; tests/test_unet_cuda.py runs it on a GPU)."""
    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu",))
    plain, one = ExportedPolicy(out, obs_transfer="arrays", host_output=False), ExportedPolicy(out)
    both = ExportedPolicy(out, pack="all", obs_transfer="buffer")
    pinned = ExportedPolicy(out, obs_transfer="pinned_buffer")
    rng = np.random.default_rng(4)
    for batch in (1, 3):
        obs = {"obs": rng.uniform(0, 512, (batch, 2, 20)).astype(np.float32)}
        key_data = np.array([2, batch], np.uint32)
        actions = plain(obs, key_data)
        np.testing.assert_array_equal(one(obs, key_data), actions)
        np.testing.assert_array_equal(both(obs, key_data), actions)
        np.testing.assert_array_equal(pinned(obs, key_data), actions)
    assert [shapes for _, _, *shapes in one._executables] == [[(1 * 160 + 8,)], [(3 * 160 + 8,)]]
    assert pinned._arguments(obs, key_data)[1].sharding.memory_kind == "pinned_host"
    result = one._run(one._fn.call, one._arguments(obs, key_data), to_host=True)
    assert result.sharding.memory_kind == "pinned_host"
    assert (
        plain._run(plain._fn.call, plain._arguments(obs, key_data), to_host=True).sharding.memory_kind == "device"
    )
    with pytest.raises(ArtifactError, match="dtype float64, expected float32"):
        one({"obs": np.zeros((1, 2, 20))}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match="obs_transfer 'one': expected one of arrays, buffer, pinned_buffer"):
        ExportedPolicy(out, obs_transfer="one")
    with pytest.raises(ArtifactError, match="'fixed_buffer': backend 'unet_kernels' only"):
        ExportedPolicy(out, obs_transfer="fixed_buffer")


def test_runtime_refuses_bad_observations_and_altered_files(workdir, tmp_path):
    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu",), batch_size=2)
    p = ExportedPolicy(out)
    good = np.zeros((2, 2, 20), np.float32)
    with pytest.raises(ArtifactError, match="dtype float64, expected float32"):
        p({"obs": good.astype(np.float64)}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match=r"shape \(2, 3, 20\), expected \(B, 2, 20\)"):
        p({"obs": np.zeros((2, 3, 20), np.float32)}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match="observation 'obs' missing"):
        p({"image": good}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match="key_data"):
        p({"obs": good}, np.zeros(2, np.int32))
    with pytest.raises(ArtifactError, match="batch 3: this policy was exported for batch 2 only"):
        p({"obs": np.zeros((3, 2, 20), np.float32)}, np.zeros(2, np.uint32))
    assert p({"obs": good}, np.zeros(2, np.uint32)).shape == (2, 8, 2)

    weights = out / "weights.npz"
    data = bytearray(weights.read_bytes())
    data[-100] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="SHA-256 differs"):
        ExportedPolicy(out)
    with pytest.raises(FileExistsError, match="exists"):
        export_policy(workdir, out, platforms=("cpu",))


def test_int8_conv_kernels_bound_the_error_and_scale_the_conv_output():
    """Per output channel: the largest |int8| is 127 and |q * scale - w| <= scale / 2; a convolution on the int8
    kernel (output scaled) equals the same convolution on the dequantized float kernel."""
    import jax.numpy as jnp

    x = jax.random.normal(jax.random.PRNGKey(1), (2, 16, 32))
    for module in (Conv1d(48, 5), Conv1d(48, 3, stride=2), ConvTranspose1d(48)):
        params = module.init(jax.random.PRNGKey(0), x)["params"]
        quantized = int8_conv_kernels({"conv": params})["conv"]
        q, scale = (np.asarray(quantized[k]) for k in ("kernel", "kernel_scale"))
        w = np.asarray(params["kernel"])
        assert q.dtype == np.int8 and scale.shape == (48,) and scale.dtype == np.float32
        np.testing.assert_array_equal(np.abs(q.astype(np.int32)).max(axis=(0, 1)), 127)
        np.testing.assert_allclose(scale, np.abs(w).max(axis=(0, 1)) / 127, rtol=1e-6)
        assert np.all(np.abs(q * scale - w) <= scale / 2 * (1 + 1e-6))
        np.testing.assert_array_equal(quantized["bias"], params["bias"])
        dequantized = {"kernel": jnp.asarray(q * scale), "bias": params["bias"]}
        np.testing.assert_allclose(
            module.apply({"params": quantized}, x), module.apply({"params": dequantized}, x), atol=1e-5, rtol=1e-5
        )


def test_int8_export_stores_int8_kernels_and_acts_like_the_float_policy(workdir, tmp_path):
    """The artifact's U-Net kernels are int8 in the file and in the function's signature; its actions equal the
    in-process policy on the quantized params bitwise (CPU) and stay close to the float policy's (same key)."""
    from dp_jax.evaluate import load_policy

    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu",), quantize="int8")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["quantization"].startswith("int8")
    policy, params, _, _ = load_policy(workdir)
    n_conv = sum(
        1
        for path, w in jax.tree_util.tree_flatten_with_path(params["denoiser"])[0]
        if jax.tree_util.keystr(path).endswith("['kernel']") and w.ndim == 3
    )
    with np.load(out / "weights.npz") as w:
        assert sum(w[f].dtype == np.int8 for f in w.files) == n_conv > 0
    assert sum(str(a.dtype) == "int8" for a in ExportedPolicy(out)._fn.in_avals) == n_conv

    obs = {"obs": np.random.default_rng(1).uniform(0, 512, (3, 2, 20)).astype(np.float32)}
    key = np.array([0, 42], np.uint32)
    exported = ExportedPolicy(out)
    actions = exported(obs, key)
    # The compiled call takes the int8 kernels as they are (one s8 parameter each, no float copy passed in).
    entry = exported.compiled_text(obs, key).split("ENTRY")[1].split("\n")[0]
    assert entry.count("s8[") == n_conv
    predict = jax.jit(policy.predict_action)
    in_process = predict(policy.quantize_params(params, "int8"), obs, jax.random.wrap_key_data(key))["action"]
    np.testing.assert_array_equal(actions, in_process)
    float_actions = np.asarray(predict(params, obs, jax.random.wrap_key_data(key))["action"])
    other_key = np.asarray(predict(params, obs, jax.random.wrap_key_data(key + 1))["action"])
    # Quantization moves the actions by well under 1% of what another noise draw moves them (0.3% measured).
    shift, spread = np.abs(actions - float_actions).mean(), np.abs(other_key - float_actions).mean()
    assert 0 < shift < 0.01 * spread


def test_int8_export_refuses_a_transformer_denoiser(tmp_path):
    from dp_jax.policy import DiffusionPolicy

    policy = DiffusionPolicy.from_config(pusht.get_config("keypoint_transformer"), {}, action_dim=2)
    with pytest.raises(ValueError, match="not a U-Net"):
        write_artifact(policy, {}, "pusht", {"obs": ((20,), "float32")}, tmp_path / "p", quantize="int8")
    assert not (tmp_path / "p").exists()


def test_kernel_prelude_with_batched_views_gives_the_per_view_condition_and_films(two_view_smoke_policy):
    """encode_views_batched runs two views' ResNets as one vmapped ResNet over their stacked weights: the same
    condition as PolicyNet.encode (one ResNet call a view). The batched prelude, on prelude_weights' matrices (the
    views' kernels stacked, the blocks' FiLM kernels side by side) and one vector of the rest, gives the same FiLMs
    and x_T as the prelude on the params, in float32."""
    from dp_jax.export import encode_views_batched, make_prelude, prelude_weights
    from dp_jax.policy import PolicyNet

    policy, params, obs = two_view_smoke_policy
    o = policy.normalize_obs(obs)
    want = policy.net.apply({"params": params}, o, method=PolicyNet.encode)
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), params["encoders_left"], params["encoders_right"])
    got = encode_views_batched(policy, stacked, o)
    assert got.shape == want.shape == (1, 2 * (2 * 64 + 2))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(want[:, :64] - want[:, 64:128]).max()) > 1e-2  # the views' own weights and images

    weights = prelude_weights(policy, params)
    encoder_kernels = [w for w in jax.tree.leaves(params["encoders_left"]) if w.ndim >= 2]
    # the views' kernels stacked, the FiLMs' as one, the step MLP's two, then the vector
    assert len(weights) == len(encoder_kernels) + 1 + 2 + 1
    assert [w.shape for w in weights[: len(encoder_kernels)]] == [(2, *w.shape) for w in encoder_kernels]
    film_width = sum(2 * c for _, c in policy.net.denoiser.residual_blocks())
    assert weights[len(encoder_kernels)].shape[1] == film_width
    d = params["denoiser"]
    n_vector = (
        2 * sum(w.size for w in jax.tree.leaves(params["encoders_left"]) if w.ndim < 2)
        + film_width
        + sum(d[n]["bias"].size for n in ("step_dense0", "step_dense1"))
    )
    assert weights[-1].shape == (n_vector,) and weights[-1].dtype == jnp.float32  # every vector it reads, no other
    key = np.array([3, 1], np.uint32)
    films, x_t = make_prelude(policy, 4)(params, obs, key)
    films_b, x_t_b = make_prelude(policy, 4, params)(weights, obs, key)
    np.testing.assert_allclose(films_b, films, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(x_t_b, x_t)
    with pytest.raises(ValueError, match="the views left, right differ in shape"):
        encode_views_batched(policy, stacked, {**o, "right": o["right"][:, :, :16]})
