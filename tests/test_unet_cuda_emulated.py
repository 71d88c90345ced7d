"""dp_jax/unet_kernels.cu's kernels and unet_kernels' host code (CudaStep, CudaSampler, the runtime's kernel
backend), run on the CPU: the kernel source built with g++
against tests/cuda_emulation/emulation.h (threads, barriers, warp shuffles, WMMA tiles, bf16 rounding and the
cp.async wait rules emulated) and driven through a NumPy stand-in for CuPy, against the float64 NumPy plan.

What this cannot show: the GPU's own WMMA fragment layouts (and whether the card's ldmatrix and mma follow the
layouts as emulated from PTX's documentation), alignment faults, NVRTC and the PDL launch path; the
GPU probe (benchmarks/unet_cuda.py) checks those on the card."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT / "tests" / "cuda_emulation")]

import fake_cupy
import unet_cuda

from dp_jax import unet_kernels
from dp_jax.models.unet1d import ConditionalUnet1D, int8_conv_kernels


@pytest.fixture(autouse=True)
def emulated_cupy(monkeypatch):
    """CuPy replaced; a programmatic dependent launch (the driver's cuLaunchKernelEx) becomes a plain launch,
    which is what it amounts to when launches run one at a time (the kernels' PDL waits are no-ops here)."""
    monkeypatch.setitem(sys.modules, "cupy", fake_cupy)
    monkeypatch.setitem(sys.modules, "cupyx", fake_cupy)
    monkeypatch.setattr(
        unet_kernels,
        "launch_pdl",
        lambda kernel, grid, block, smem, args: kernel(grid, block, args, shared_mem=smem),
    )


def _unet(down_dims, n_steps: int):
    """(params with every 1-D parameter off its init, {block: (n_steps, 2 C)} FiLMs, (16, 10) sample)."""
    net = ConditionalUnet1D(down_dims, 5, 8, 32)
    sample = jax.random.normal(jax.random.PRNGKey(1), (1, 16, 10))
    cond = jax.random.normal(jax.random.PRNGKey(2), (n_steps, 7))
    params = net.init(jax.random.PRNGKey(0), sample, jnp.zeros((1,), jnp.int32), cond[:1])["params"]
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    params = jax.tree.unflatten(
        tree, [v + 0.1 * jax.random.normal(k, v.shape) if v.ndim == 1 else v for v, k in zip(leaves, keys)]
    )
    films = net.films(params, jnp.arange(n_steps) * 7, cond)
    return params, {k: np.asarray(v) for k, v in films.items()}, np.asarray(sample[0])


@pytest.mark.parametrize("max_warps, merge", [(1, False), (8, True)])
def test_bf16_step_split_k_matches_the_plan(max_warps, merge):
    """(128, 256) channels: the 128+ channel launches in 8-warp blocks, or in 1-warp blocks (16 channels a block,
    XLA's batch-1 GEMM shape); input channels split over up to 8 blocks, two GroupNorm groups a slice; the three
    residual 1x1 convolutions in their blocks' first launches (merge) or in launches of their own."""
    params, films, sample = _unet((128, 256), 1)
    plan = unet_kernels.unet_plan((128, 256), 10)
    step = unet_kernels.CudaStep(
        plan, jax.tree.map(np.asarray, params), films, sample, target_blocks=64 // max_warps, max_warps=max_warps,
        merge_residuals=merge,
    )  # fmt: skip
    assert {g[0][0] for g in step.grids} == {1, max_warps} and max(g[1][1] for g in step.grids) == 8
    residuals = [i for i, l in enumerate(plan) if l.param.endswith("residual_conv")]
    assert len(residuals) == 3 and len(step.grids) == len(plan) - 3 * merge
    assert sorted(i for g in step.groups for i in g) == list(range(len(plan)))
    step.run()
    rounded = jax.tree.map(
        lambda v: np.asarray(v.astype(jnp.bfloat16).astype(jnp.float32)) if v.ndim == 3 else v, params
    )
    reference = unet_kernels.run_plan(
        plan, jax.tree.map(np.asarray, rounded), {k: v[0] for k, v in films.items()}, sample
    )
    errors = {l.out: unet_cuda.rel_err(step.buffers[l.out], reference[l.out]) for l in plan}
    assert max(errors.values()) < 1e-2, errors  # bf16 inputs of each product; a wrong index gives O(1)
    for launch in plan:  # rows at or past each layer's length stay zero
        assert not np.any(np.asarray(step.buffers[launch.out])[launch.t_out :])


def test_int8_ddim_steps_match_the_plan_with_dequantized_kernels():
    """Two denoising steps with their own FiLMs, each followed by the ddim_update kernel, on int8 kernels: the
    128-channel launches in 8-warp blocks (each lane widens its own mma fragments), the 32-channel in one."""
    params, films, sample = _unet((32, 128), 2)
    quantized = jax.tree.map(np.asarray, int8_conv_kernels(params))
    coef = np.array([[1.3, 0.6, 0.9, 0.4, 1.0], [1.1, 0.4, 1.0, 0.0, 0.0]], np.float32)
    plan = unet_kernels.unet_plan((32, 128), 10)
    step = unet_kernels.CudaStep(plan, quantized, films, sample, target_blocks=4, ddim=coef, merge_residuals=True)
    assert {kind for kind, *_ in step.grids} == {(1, True), (8, True)}
    assert [len(g) for g in step.groups].count(2) == 3  # each residual convolution with its block's first
    exact = jax.tree.map(np.asarray, unet_cuda.dequantized(quantized))
    x = sample.astype(np.float64)
    for i, c in enumerate(coef):
        step.run(step=i)
        eps = unet_kernels.run_plan(plan, exact, {k: v[i] for k, v in films.items()}, x)["final_conv/out"]
        x0 = (x - c[1] * eps) * c[0]
        x = c[2] * (np.clip(x0, -1, 1) if c[4] else x0) + c[3] * eps
        assert unet_cuda.rel_err(step.buffers["final_conv/out"], eps) < 1e-2
        assert unet_cuda.rel_err(step.buffers["sample"], x) < 1e-2
    assert np.abs(x - sample).max() > 0.1  # the steps moved the sample


def test_runtime_kernel_backend_gives_the_exported_functions_actions(tmp_path, smoke_unet_policy):
    """An artifact exported with unet_kernels: its DDIM loop on the (emulated) kernels against its XLA function;
    the observations copied into one fixed device buffer (obs_transfer "fixed_buffer") give the same actions, and
    so (up to rounding) do the residual 1x1 convolutions in launches of their own instead of in their blocks' first
    launches (merge_residuals=False against the default)."""
    from dp_jax.export import write_artifact
    from dp_jax.runtime import ArtifactError, ExportedPolicy

    policy, params, rng = smoke_unet_policy((16, 32))
    out = write_artifact(policy, params, "pusht", {"obs": ((20,), "float32")}, tmp_path / "p", "ddim", 3,
                         platforms=("cpu",), unet_kernels=True)  # fmt: skip

    kernels, xla = ExportedPolicy(out, backend="unet_kernels", target_blocks=4), ExportedPolicy(out)
    fixed = ExportedPolicy(out, backend="unet_kernels", target_blocks=4, obs_transfer="fixed_buffer")
    separate = ExportedPolicy(out, backend="unet_kernels", target_blocks=4, merge_residuals=False)
    assert len(kernels.sampler.step.launches()) < len(separate.sampler.step.launches())
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["unet_kernels"]["prelude_batch_views"] is False  # a policy without camera views
    for seed in range(2):
        obs = {"obs": rng.uniform(0, 512, (1, 2, 20)).astype(np.float32)}
        key_data = np.array([0, seed], np.uint32)
        got, want = kernels(obs, key_data), xla(obs, key_data)
        assert got.shape == want.shape == (1, 8, 2) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, atol=2.0)  # pixels of the 512-pixel workspace; bf16 products
        assert np.abs(want - want.mean()).max() > 20  # the actions differ from one another by more than that
        np.testing.assert_array_equal(fixed(obs, key_data), got)
        np.testing.assert_allclose(separate(obs, key_data), got, atol=0.05)
    inputs = kernels.prelude(obs, key_data)  # the two phases a profile times alone
    films = sum(2 * c for _, c in policy.net.denoiser.residual_blocks())
    assert inputs.shape == (3 * films + 16 * 2,)  # a row of FiLMs per DDIM step, then x_T
    np.testing.assert_array_equal(kernels.sampler(np.asarray(inputs)), kernels.sampler(inputs))  # host or device
    with pytest.raises(ArtifactError, match="prelude: backend 'xla' has none"):
        xla.prelude(obs, key_data)
    with pytest.raises(ArtifactError, match="batch 2: backend 'unet_kernels' runs batch 1 only"):
        kernels({"obs": np.zeros((2, 2, 20), np.float32)}, np.zeros(2, np.uint32))
    bare = write_artifact(policy, params, "pusht", {"obs": ((20,), "float32")}, tmp_path / "q", platforms=("cpu",))
    with pytest.raises(ArtifactError, match="exported without --unet_kernels"):
        ExportedPolicy(bare, backend="unet_kernels")


def test_runtime_batched_prelude_gives_the_per_view_preludes_films(tmp_path, two_view_smoke_policy):
    """A two-view artifact exported with prelude_batch_views (its default, None, for two views of one shape): the
    runtime makes the prelude's weights once (prelude_weights.jaxexport) and its prelude gives the FiLMs and x_T of
    the per-view prelude's artifact (prelude_batch_views=False)."""
    from dp_jax.export import write_artifact
    from dp_jax.runtime import ExportedPolicy

    policy, params, obs = two_view_smoke_policy
    spec = {"left": ((40, 40, 3), "uint8"), "right": ((40, 40, 3), "uint8"), "agent_pos": ((2,), "float32")}
    kernels = {"unet_kernels": True, "platforms": ("cpu",)}
    outs = [
        write_artifact(
            policy, params, "pusht", spec, tmp_path / f"p{b}", "ddim", 3, prelude_batch_views=b, **kernels
        )
        for b in (False, None)
    ]
    manifests = [json.loads((out / "manifest.json").read_text()) for out in outs]
    assert "prelude_weights.jaxexport" in manifests[1]["sha256"] and not manifests[0]["unet_kernels"].get(
        "prelude_weights"
    )
    assert [m["unet_kernels"]["prelude_batch_views"] for m in manifests] == [False, True]
    obs = {k: np.asarray(v) for k, v in obs.items()}
    key_data = np.array([2, 7], np.uint32)
    inputs, inputs_b = (
        np.asarray(ExportedPolicy(out, backend="unet_kernels", target_blocks=4).prelude(obs, key_data))
        for out in outs
    )
    n_films = 3 * sum(2 * c for _, c in policy.net.denoiser.residual_blocks())  # then x_T, (16, 2)
    assert inputs.shape == inputs_b.shape == (n_films + 16 * 2,)
    np.testing.assert_allclose(inputs_b[:n_films], inputs[:n_films], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(inputs_b[n_films:], inputs[n_films:])
