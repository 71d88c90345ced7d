"""The PyTorch baseline (benchmarks/torch_baseline) builds dp_jax's networks and sampler arithmetic exactly.

Needs torch and the project in one environment; it lives outside the default test paths (see README.md here).
"""

import math

import numpy as np
import pytest
import torch

from benchmarks.torch_baseline import bench
from benchmarks.torch_baseline.models import (
    ConditionalUnet1D,
    ResNet18Encoder,
    Schedule,
    TransformerDenoiser,
    alphas_cumprod_cosine,
    count_params,
    ddim_step,
    ddpm_step,
    sinusoidal_embedding,
)

pytestmark = pytest.mark.torch

# dp_jax's exact parameter counts (jax.tree.leaves of the Flax params).
UNET_KEYPOINT = 65_783_298  # Da 2, cond 40 (2 x 20), down (256, 512, 1024), k5, step emb 256
UNET_IMAGE = 251_511_938  # Da 2, cond 132 (2 x (64 + 2)), down (512, 1024, 2048), k5, step emb 128
UNET_TWO_VIEW = 255_612_042  # Da 10, cond 274 (2 x (64 + 64 + 9)), down (512, 1024, 2048), k5, step emb 128
RESNET18 = 11_197_088
TRANSFORMER_KEYPOINT = 8_965_122  # Da 2, cond 20 per step, To 2, Tp 16, 8 layers, 4 heads, 256 wide
TRANSFORMER_IMAGE = 8_976_898  # the same with cond 66 per step (64 image features + 2 agent position)


@pytest.mark.parametrize(
    "action_dim, cond_dim, down_dims, dsed, expected",
    [
        (2, 40, (256, 512, 1024), 256, UNET_KEYPOINT),
        (2, 132, (512, 1024, 2048), 128, UNET_IMAGE),
        (10, 274, (512, 1024, 2048), 128, UNET_TWO_VIEW),
    ],
)
def test_unet_param_count_matches_dp_jax(action_dim, cond_dim, down_dims, dsed, expected):
    with torch.device("meta"):
        net = ConditionalUnet1D(action_dim, cond_dim, down_dims, 5, 8, dsed)
    assert count_params(net) == expected


@pytest.mark.parametrize("image_hw", [None, (84, 84), (76, 76)])
def test_resnet18_param_count_matches_dp_jax(image_hw):
    assert count_params(ResNet18Encoder(image_hw=image_hw)) == RESNET18


def test_transformer_param_count_matches_dp_jax():
    assert count_params(TransformerDenoiser(2, 20, 16, 2)) == TRANSFORMER_KEYPOINT
    assert count_params(TransformerDenoiser(2, 66, 16, 2)) == TRANSFORMER_IMAGE


def test_bench_policies_param_counts():
    counts = {}
    names = ("pusht_keypoint_cnn", "pusht_image_cnn", "robomimic_two_view_image_cnn", "pusht_image_transformer")
    for name in names:
        cfg = bench.CONFIGS[name]
        stats = {k: (torch.ones(d), torch.zeros(d)) for k, d in {**cfg.lowdim, "action": cfg.action_dim}.items()}
        with torch.device("meta"):
            counts[name] = count_params(bench.Policy(cfg, stats))
    assert counts == {
        "pusht_keypoint_cnn": UNET_KEYPOINT,
        "pusht_image_cnn": UNET_IMAGE + RESNET18,
        "robomimic_two_view_image_cnn": UNET_TWO_VIEW + 2 * RESNET18,
        "pusht_image_transformer": TRANSFORMER_IMAGE + RESNET18,
    }


def test_unet_output_shape():
    torch.manual_seed(0)
    net = ConditionalUnet1D(2, 40, (32, 64, 128), 5, 8, 32)
    out = net(torch.randn(3, 16, 2), torch.tensor([0, 5, 99]), torch.randn(3, 40))
    assert out.shape == (3, 16, 2)
    assert torch.isfinite(out).all()
    # a scalar step broadcasts over the batch
    assert net(torch.randn(3, 16, 2), torch.tensor(7), torch.randn(3, 40)).shape == (3, 16, 2)
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(1, 10, 2), torch.tensor([0]), torch.randn(1, 40))


@pytest.mark.parametrize("hw", [(84, 84), (76, 76)])
def test_resnet18_output_shape(hw):
    enc = ResNet18Encoder(image_hw=hw)
    feats = enc(torch.rand(2, 3, *hw) * 2 - 1)
    assert feats.shape == (2, 64)
    # the precomputed mesh buffer equals the one built on the fly
    assert enc.spatial_softmax.mesh.shape == (9, 2)
    assert torch.equal(enc.spatial_softmax.mesh, enc.spatial_softmax._make_mesh(3, 3))


def test_transformer_output_shape():
    net = TransformerDenoiser(2, 20, 16, 2).eval()
    assert net(torch.randn(3, 16, 2), torch.tensor([0, 5, 99]), torch.randn(3, 2, 20)).shape == (3, 16, 2)


# -------------------------------------------------------------------------------------------------------------
# Sampler arithmetic: numpy transcription of dp_jax.diffusion (float32), then dp_jax itself where jax is present.
# -------------------------------------------------------------------------------------------------------------


def _np_ddim(abar, eps, t, prev_t, x_t):
    f = np.float32
    a_t = abar[t] if t >= 0 else f(1)
    a_p = abar[prev_t] if prev_t >= 0 else f(1)
    x0 = np.clip((x_t - np.sqrt(f(1) - a_t) * eps) / np.sqrt(a_t), -1, 1)
    return np.sqrt(a_p) * x0 + np.sqrt(f(1) - a_p) * eps


def _np_ddpm_mean_and_var(abar, eps, t, prev_t, x_t):
    f = np.float32
    a_t = abar[t]
    a_p = abar[prev_t] if prev_t >= 0 else f(1)
    x0 = np.clip((x_t - np.sqrt(f(1) - a_t) * eps) / np.sqrt(a_t), -1, 1)
    alpha = a_t / a_p
    mean = (np.sqrt(a_p) * (f(1) - alpha) / (f(1) - a_t)) * x0 + (
        np.sqrt(alpha) * (f(1) - a_p) / (f(1) - a_t)
    ) * x_t
    var = np.maximum((f(1) - a_p) / (f(1) - a_t) * (f(1) - alpha), f(1e-20))
    return mean, var


def _step_pairs():
    sch = Schedule(100)
    return [p for n in (16, 10, 100) for p in sch.timesteps(n)][::7] + [(99, 93), (6, 0), (0, -1), (5, -1)]


def test_inference_timesteps_leading_spacing():
    sch = Schedule(100)
    assert [t for t, _ in sch.timesteps(16)] == list(range(90, -1, -6))
    assert sch.timesteps(16)[-1] == (0, -6)
    assert [t for t, _ in sch.timesteps(10)] == list(range(90, -1, -10))
    assert sch.timesteps(100)[0] == (99, 98) and sch.timesteps(100)[-1] == (0, -1)


@pytest.mark.parametrize("t, prev_t", _step_pairs())
def test_ddim_step_matches_numpy(t, prev_t):
    sch = Schedule(100)
    rng = np.random.default_rng(t)
    eps = rng.standard_normal((4, 16, 2)).astype(np.float32)
    x_t = (2 * rng.standard_normal((4, 16, 2))).astype(np.float32)
    got = ddim_step(sch.abar(t), sch.abar(prev_t), torch.from_numpy(eps), torch.from_numpy(x_t)).numpy()
    want = _np_ddim(sch.alphas_cumprod.numpy(), eps, t, prev_t, x_t)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("t, prev_t", [(99, 98), (50, 49), (1, 0), (0, -1), (90, 84)])
def test_ddpm_step_matches_numpy(t, prev_t):
    sch = Schedule(100)
    rng = np.random.default_rng(t)
    eps, x_t, z = (rng.standard_normal((4, 16, 2)).astype(np.float32) for _ in range(3))
    got = ddpm_step(
        sch.abar(t),
        sch.abar(prev_t),
        torch.from_numpy(eps),
        torch.from_numpy(x_t),
        torch.from_numpy(z),
        add_variance=t > 0,
    ).numpy()
    mean, var = _np_ddpm_mean_and_var(sch.alphas_cumprod.numpy(), eps, t, prev_t, x_t)
    want = mean + (np.sqrt(var) * z if t > 0 else 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_schedule_is_the_capped_cosine():
    abar = alphas_cumprod_cosine(100)
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - f((i + 1) / 100) / f(i / 100), 0.999) for i in range(100)]
    np.testing.assert_allclose(abar, np.cumprod(1 - np.asarray(betas)), rtol=1e-12)


def test_sinusoidal_embedding_layout():
    emb = sinusoidal_embedding(torch.tensor([0, 3]), 8).numpy()
    freqs = np.exp(np.arange(4) * -(math.log(10000.0) / 3))
    np.testing.assert_allclose(emb[1], np.concatenate([np.sin(3 * freqs), np.cos(3 * freqs)]), rtol=1e-6)
    np.testing.assert_allclose(emb[0], [0, 0, 0, 0, 1, 1, 1, 1])


@pytest.mark.parametrize("t, prev_t", _step_pairs())
def test_ddim_step_matches_dp_jax(t, prev_t):
    from dp_jax import diffusion

    schedule = diffusion.make_schedule("squaredcos_cap_v2", 100)
    sch = Schedule(100)
    np.testing.assert_array_equal(sch.alphas_cumprod.numpy(), np.asarray(schedule.alphas_cumprod))
    rng = np.random.default_rng(t + 1000)
    eps = rng.standard_normal((4, 16, 2)).astype(np.float32)
    x_t = (2 * rng.standard_normal((4, 16, 2))).astype(np.float32)
    got = ddim_step(sch.abar(t), sch.abar(prev_t), torch.from_numpy(eps), torch.from_numpy(x_t)).numpy()
    want = np.asarray(diffusion.ddim_step(schedule, eps, t, prev_t, x_t))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("t, prev_t", [(99, 98), (50, 49), (90, 84), (0, -1)])
def test_ddpm_step_matches_dp_jax(t, prev_t):
    import jax

    from dp_jax import diffusion

    schedule = diffusion.make_schedule("squaredcos_cap_v2", 100)
    sch = Schedule(100)
    rng = np.random.default_rng(t + 2000)
    eps, x_t = (rng.standard_normal((4, 16, 2)).astype(np.float32) for _ in range(2))
    key = jax.random.PRNGKey(t)
    z = np.array(jax.random.normal(key, x_t.shape, np.float32))  # the noise dp_jax draws with this key
    got = ddpm_step(
        sch.abar(t),
        sch.abar(prev_t),
        torch.from_numpy(eps),
        torch.from_numpy(x_t),
        torch.from_numpy(z),
        add_variance=t > 0,
    ).numpy()
    want = np.asarray(diffusion.ddpm_step(schedule, eps, t, prev_t, x_t, key))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_window_table_matches_dp_jax():
    from dp_jax.data import sequence  # numpy only

    ends = np.array([30, 47, 90])
    want = sequence.window_index_table(ends, 16, pad_before=1, pad_after=7)
    np.testing.assert_array_equal(bench.window_table(ends, 16, 1, 7), want)


def test_random_crop_is_a_per_image_window():
    images = torch.arange(5 * 10 * 12 * 3, dtype=torch.int32).reshape(5, 10, 12, 3)
    torch.manual_seed(0)
    crops = bench.random_crop(images, 6, 7)
    assert crops.shape == (5, 6, 7, 3)
    for i in range(5):
        top, left = divmod(int(crops[i, 0, 0, 0] - images[i, 0, 0, 0]) // 3, 12)
        assert torch.equal(crops[i], images[i, top : top + 6, left : left + 7])
    assert torch.equal(bench.center_crop(images, 6, 8), images[:, 2:8, 2:10])


def test_bench_cpu_smoke(tmp_path):
    out = tmp_path / "bench.json"
    bench.main(
        [
            "--device=cpu",
            "--configs=pusht_keypoint_cnn",
            "--modes=eager_fp32",
            "--steps=1",
            "--warmup=1",
            "--batch_size=2",
            "--data_steps=200",
            "--infer_configs=pusht_keypoint_cnn",
            "--infer_modes=eager_fp32",
            "--samplers=ddim10",
            "--latency_calls=1",
            "--throughput_calls=1",
            "--eval_batch=2",
            f"--out={out}",
        ]
    )
    import json

    result = json.loads(out.read_text())
    (train,) = result["train_rows"]
    assert "error" not in train and train["n_params"] == UNET_KEYPOINT and math.isfinite(train["final_loss"])
    assert [r["kind"] for r in result["infer_rows"]] == ["latency", "throughput"]
    assert all("error" not in r for r in result["infer_rows"])


def test_bench_cpu_smoke_image_path(tmp_path):
    """Image pipeline (crop, ResNet-18, bf16 autocast, DDPM) through the CLI on a small U-Net."""
    import json

    out = tmp_path / "bench.json"
    bench.main(
        [
            "--device=cpu",
            "--configs=smoke_image_cnn",
            "--modes=eager_fp32,bf16_autocast",
            "--steps=2",
            "--warmup=1",
            "--infer_configs=smoke_image_cnn",
            "--infer_modes=eager_fp32",
            "--samplers=ddim10,ddpm100",
            "--latency_calls=2",
            "--throughput_calls=1",
            "--eval_batch=4",
            f"--out={out}",
        ]
    )
    result = json.loads(out.read_text())
    assert [r["mode"] for r in result["train_rows"]] == ["eager_fp32", "bf16_autocast"]
    for row in result["train_rows"]:
        assert "error" not in row, row.get("traceback")
        assert row["adamw"] == "fused" and math.isfinite(row["final_loss"]) and row["ms_per_step"] > 0
    assert [(r["kind"], r["sampler"]) for r in result["infer_rows"]] == [
        ("latency", "ddim10"),
        ("latency", "ddpm100"),
        ("throughput", "ddim16"),
    ]
    assert all("error" not in r for r in result["infer_rows"]), [r.get("error") for r in result["infer_rows"]]
