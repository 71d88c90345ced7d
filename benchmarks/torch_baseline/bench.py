r"""PyTorch baseline for dp_jax's training throughput and inference latency, on the same GPU in the same run.

  python benchmarks/torch_baseline/bench.py \
      --configs=pusht_keypoint_cnn,pusht_image_cnn,robomimic_two_view_image_cnn \
      --modes=eager_fp32,bf16_autocast,compile --out=FILE.json
  python benchmarks/torch_baseline/bench.py --device=cpu --steps=2 ...   # smoke test (tiny step counts)

Training rows mirror benchmarks/train_throughput.py: the whole (synthetic) replay buffer lives on the device; each
step draws window indices on the device, gathers (B, To) observations and (B, Tp) actions, random-crops images,
normalizes, runs forward + backward of the epsilon MSE, AdamW (warmup-cosine LR, stepped per batch) and the EMA
update (decay 1 - (1 + step)^-0.75, torch._foreach_lerp_). Nothing in the timed loop reads a value back to the host;
`steps` timed steps after `warmup` steps, bracketed by torch.cuda.synchronize().
With --gpu_busy=N (CUDA only), N more steps run under torch.profiler and the row adds the kernels' busy time per
step and its fraction of the timed step's wall time; well under 1 means the step waits on the host.

Training modes (--modes):
  eager_fp32     float32, PyTorch's default TF32 flags left as they are (recorded per row)
  eager_tf32     float32 with TF32 matmuls and convolutions allowed (XLA's default on GPU, for comparison)
  bf16_autocast  eager, torch.autocast(bfloat16); float32 master weights, EMA and optimizer
  compile        torch.compile (mode --compile_mode) of the loss (crop/normalize/noise/forward), fp32 defaults
  compile_tf32   as compile, with TF32 allowed
  compile_bf16   as compile, under bf16 autocast
Inference (--infer_configs, --infer_modes eager_fp32,cudagraph_fp32,cudagraph_bf16,...): batch-1 latency of
predict_action for each --samplers entry (center crop + normalize, encoder once, denoiser loop, unnormalize, the
executed slice copied to the host), p50/p99 over --latency_calls calls; and batch --eval_batch throughput for DDIM 16.
"cudagraph" captures the whole predict_action (encoder + every sampler step) in one torch.cuda.CUDAGraph.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import gc
import json
import math
import os
import platform
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.torch_baseline.models import (
    ConditionalUnet1D,
    ResNet18Encoder,
    Schedule,
    TransformerDenoiser,
    add_noise,
    count_params,
    ddim_step,
    ddpm_step,
)

TO, TA, TP = 2, 8, 16  # n_obs_steps, n_action_steps, horizon
K = 100  # train diffusion steps


# ---------------------------------------------------------------------------------------------------------------
# Configs
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class BenchConfig:
    name: str
    action_dim: int
    lowdim: dict  # key -> dims
    images: dict = field(default_factory=dict)  # key -> (H, W) stored size
    crop: tuple | None = None
    backbone: str = "unet"
    down_dims: tuple = (256, 512, 1024)
    dsed: int = 256
    kernel_size: int = 5
    batch_size: int = 256
    n_steps: int = 25650  # replay buffer length
    n_episodes: int = 206
    lr: float = 1e-4
    betas: tuple = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    total_steps: int = 40_000
    p_drop_attn: float = 0.3


CONFIGS = {
    # Push-T keypoints: 9 block keypoints + agent position = 20 dims; U-Net 65.8M.
    "pusht_keypoint_cnn": BenchConfig("pusht_keypoint_cnn", 2, {"obs": 20}),
    # Push-T image: 96x96 RGB cropped to 84x84, agent position 2 dims; ResNet-18 + U-Net 251.5M.
    "pusht_image_cnn": BenchConfig(
        "pusht_image_cnn",
        2,
        {"agent_pos": 2},
        {"image": (96, 96)},
        (84, 84),
        down_dims=(512, 1024, 2048),
        dsed=128,
        batch_size=64,
        total_steps=60_000,
    ),
    # Robomimic-style: two 84x84 views cropped to 76x76, 9 low-dim dims (eef pos 3 + quat 4 + gripper 2),
    # 10-dim abs actions (pos 3 + rot6d + gripper); buffer the size of Lift ph (200 demos, 9666 steps).
    "robomimic_two_view_image_cnn": BenchConfig(
        "robomimic_two_view_image_cnn",
        10,
        {"low_dim": 9},
        {"agentview_image": (84, 84), "robot0_eye_in_hand_image": (84, 84)},
        (76, 76),
        down_dims=(512, 1024, 2048),
        dsed=128,
        batch_size=64,
        n_steps=9666,
        n_episodes=200,
        total_steps=60_000,
    ),
    # Push-T keypoints with the transformer denoiser (8 layers, 4 heads, 256 wide): 9.0M.
    "pusht_keypoint_transformer": BenchConfig(
        "pusht_keypoint_transformer",
        2,
        {"obs": 20},
        backbone="transformer",
        betas=(0.9, 0.95),
        weight_decay=1e-1,
        warmup_steps=1000,
    ),
    # Push-T image with the transformer denoiser: ResNet-18 on 96x96 cropped to 84x84 + agent position, 64 + 2
    # conditioning dims per observation step; AdamW weight decay 1e-3 and attention dropout 0.1 (configs/pusht.py).
    "pusht_image_transformer": BenchConfig(
        "pusht_image_transformer",
        2,
        {"agent_pos": 2},
        {"image": (96, 96)},
        (84, 84),
        backbone="transformer",
        batch_size=64,
        betas=(0.9, 0.95),
        weight_decay=1e-3,
        warmup_steps=1000,
        total_steps=60_000,
        p_drop_attn=0.1,
    ),
    # Not a paper config: a small image CNN (full ResNet-18, small U-Net) that runs in seconds on a CPU (tests).
    "smoke_image_cnn": BenchConfig(
        "smoke_image_cnn",
        2,
        {"agent_pos": 2},
        {"image": (32, 32)},
        (28, 28),
        down_dims=(32, 64, 128),
        dsed=32,
        batch_size=4,
        n_steps=600,
        n_episodes=10,
    ),
}

TRAIN_MODES = {  # name: (compiled, precision)
    "eager_fp32": (False, "fp32"),
    "eager_tf32": (False, "tf32"),
    "bf16_autocast": (False, "bf16"),
    "compile": (True, "fp32"),
    "compile_tf32": (True, "tf32"),
    "compile_bf16": (True, "bf16"),
}
INFER_MODES = {  # name: (cuda graph, precision)
    "eager_fp32": (False, "fp32"),
    "eager_tf32": (False, "tf32"),
    "eager_bf16": (False, "bf16"),
    "cudagraph_fp32": (True, "fp32"),
    "cudagraph_tf32": (True, "tf32"),
    "cudagraph_bf16": (True, "bf16"),
}
SAMPLERS = {"ddim16": ("ddim", 16), "ddim10": ("ddim", 10), "ddpm100": ("ddpm", 100)}


# ---------------------------------------------------------------------------------------------------------------
# Data on the device
# ---------------------------------------------------------------------------------------------------------------


def window_table(episode_ends: np.ndarray, horizon: int, pad_before: int, pad_after: int) -> np.ndarray:
    """(n_windows, horizon) buffer indices; windows overhang episode edges by repeating the edge frames."""
    rows, start = [], 0
    for end in episode_ends:
        length = end - start
        for s in range(-pad_before, length - horizon + pad_after + 1):
            rows.append(np.clip(start + s + np.arange(horizon), start, end - 1))
        start = end
    return np.stack(rows).astype(np.int64)


class DeviceData:
    """Synthetic replay buffer of the config's shapes, on the device, plus min-max normalizer stats."""

    def __init__(self, cfg: BenchConfig, device: torch.device, n_steps: int, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        rng = np.random.default_rng(seed)
        n_eps = max(1, min(cfg.n_episodes, n_steps // 40))
        lengths = rng.multinomial(n_steps - 20 * n_eps, np.ones(n_eps) / n_eps) + 20
        ends = np.cumsum(lengths)
        self.windows = torch.from_numpy(window_table(ends, TP, TO - 1, TA - 1)).to(device)
        self.arrays, self.stats = {}, {}
        for k, d in {**cfg.lowdim, "action": cfg.action_dim}.items():
            x = torch.rand(n_steps, d, generator=g) * 512.0
            self.arrays[k] = x.to(device)
            lo, hi = x.min(0).values, x.max(0).values
            scale = 2.0 / (hi - lo)
            self.stats[k] = (scale.to(device), (-1.0 - scale * lo).to(device))
        for k, (h, w) in cfg.images.items():
            self.arrays[k] = torch.randint(0, 256, (n_steps, h, w, 3), dtype=torch.uint8, generator=g).to(device)

    def sample(self, keys, batch_size: int) -> dict:
        """Uniform windows with replacement: obs (B, To, ...) and action (B, Tp, Da). No host sync."""
        idx = torch.randint(0, self.windows.shape[0], (batch_size,), device=self.windows.device)
        rows = self.windows[idx]
        batch = {k: self.arrays[k][rows[:, :TO]] for k in keys}
        batch["action"] = self.arrays["action"][rows]
        return batch


def random_crop(images: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(N, H, W, C) -> (N, h, w, C), each image at its own uniform offset, one gather on the device."""
    n, hh, ww, _ = images.shape
    dev = images.device
    tops = torch.randint(0, hh - h + 1, (n, 1), device=dev) + torch.arange(h, device=dev)  # (N, h)
    lefts = torch.randint(0, ww - w + 1, (n, 1), device=dev) + torch.arange(w, device=dev)  # (N, w)
    return images[torch.arange(n, device=dev)[:, None, None], tops[:, :, None], lefts[:, None, :]]


def center_crop(images: torch.Tensor, h: int, w: int) -> torch.Tensor:
    _, hh, ww, _ = images.shape
    top, left = int(round((hh - h) / 2.0)), int(round((ww - w) / 2.0))
    return images[:, top : top + h, left : left + w]


# ---------------------------------------------------------------------------------------------------------------
# Policy
# ---------------------------------------------------------------------------------------------------------------


class Policy(nn.Module):
    """One ResNet-18 per view + denoiser; normalization, loss and predict_action as dp_jax.policy does them."""

    def __init__(self, cfg: BenchConfig, stats: dict):
        super().__init__()
        self.cfg = cfg
        self.image_keys = tuple(cfg.images)
        self.lowdim_keys = tuple(cfg.lowdim)
        self.encoders = nn.ModuleDict({k: ResNet18Encoder(image_hw=cfg.crop) for k in self.image_keys})
        feat = 64 * len(self.image_keys) + sum(cfg.lowdim.values())
        if cfg.backbone == "unet":
            self.denoiser = ConditionalUnet1D(
                cfg.action_dim, TO * feat, cfg.down_dims, cfg.kernel_size, 8, cfg.dsed
            )
        else:
            self.denoiser = TransformerDenoiser(cfg.action_dim, feat, TP, TO, p_drop_attn=cfg.p_drop_attn)
        for k, (scale, offset) in stats.items():
            self.register_buffer(f"scale_{k}", scale.clone(), persistent=False)
            self.register_buffer(f"offset_{k}", offset.clone(), persistent=False)
        self.schedule = None  # set by bench (needs the device)

    def normalize(self, k, x):
        return x * getattr(self, f"scale_{k}") + getattr(self, f"offset_{k}")

    def unnormalize(self, k, x):
        return (x - getattr(self, f"offset_{k}")) / getattr(self, f"scale_{k}")

    def normalize_obs(self, obs: dict, train: bool) -> dict:
        out = {k: self.normalize(k, obs[k].float()) for k in self.lowdim_keys}
        for k in self.image_keys:
            images = obs[k]
            b, t = images.shape[:2]
            flat = images.reshape(b * t, *images.shape[2:])
            flat = random_crop(flat, *self.cfg.crop) if train else center_crop(flat, *self.cfg.crop)
            flat = flat.permute(0, 3, 1, 2).float() * (2.0 / 255.0) - 1.0  # (BT, 3, h, w) in [-1, 1]
            out[k] = flat.reshape(b, t, *flat.shape[1:])
        return out

    def encode(self, nobs: dict) -> torch.Tensor:
        feats = []
        for k in self.image_keys:
            x = nobs[k]
            b, t = x.shape[:2]
            feats.append(self.encoders[k](x.reshape(b * t, *x.shape[2:])).reshape(b, t, -1))
        feats += [nobs[k] for k in self.lowdim_keys]
        cond = torch.cat(feats, dim=-1)  # promotes to float32 when bf16 image features meet float32 low-dim obs
        return cond.reshape(cond.shape[0], -1) if self.cfg.backbone == "unet" else cond

    def loss(self, batch: dict) -> torch.Tensor:
        nobs = self.normalize_obs(batch, train=True)
        actions = self.normalize("action", batch["action"])
        noise = torch.randn_like(actions)
        t = torch.randint(0, K, (actions.shape[0],), device=actions.device)
        noisy = add_noise(self.schedule.alphas_cumprod, actions, noise, t)
        eps = self.denoiser(noisy, t, self.encode(nobs))
        return F.mse_loss(eps.float(), noise)

    def predict_action(self, obs: dict, method: str, n_steps: int) -> torch.Tensor:
        """Raw obs (B, To, ...) -> executed actions (B, Ta, Da), dataset units. No host syncs."""
        cond = self.encode(self.normalize_obs(obs, train=False))
        b = cond.shape[0]
        x = torch.randn(b, TP, self.cfg.action_dim, device=cond.device)
        sch = self.schedule
        for t, prev in sch.timesteps(n_steps):
            eps = self.denoiser(x, torch.full((b,), t, device=cond.device, dtype=torch.long), cond)
            if method == "ddim":
                x = ddim_step(sch.abar(t), sch.abar(prev), eps, x)
            else:
                x = ddpm_step(sch.abar(t), sch.abar(prev), eps, x, torch.randn_like(x), add_variance=t > 0)
        return self.unnormalize("action", x)[:, TO - 1 : TO - 1 + TA]


# ---------------------------------------------------------------------------------------------------------------
# Precision flags
# ---------------------------------------------------------------------------------------------------------------


def tf32_flags() -> dict:
    out = {
        "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
        "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
    }
    return out


@contextlib.contextmanager
def precision(kind: str, device: torch.device):
    """fp32: PyTorch defaults untouched; tf32: allow TF32 matmul + conv; bf16: autocast to bfloat16."""
    saved = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    try:
        if kind == "tf32":
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def autocast(kind: str, device: torch.device):
    if kind == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ---------------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------------


def make_optimizer(policy: Policy, cfg: BenchConfig):
    """AdamW (fused when available, else foreach) + warmup-cosine LambdaLR; transformer skips decay on some."""
    if cfg.backbone == "transformer":
        groups = policy.denoiser.param_groups(cfg.weight_decay)
        if len(policy.encoders):  # the reference's obs-encoder group
            groups.append({"params": list(policy.encoders.parameters()), "weight_decay": 1e-6})
    else:
        groups = [{"params": list(policy.parameters()), "weight_decay": cfg.weight_decay}]
    kw = dict(lr=cfg.lr, betas=cfg.betas, eps=1e-8, weight_decay=cfg.weight_decay)
    try:
        opt, impl = torch.optim.AdamW(groups, fused=True, **kw), "fused"
    except Exception as e:  # noqa: BLE001 (older CPU builds have no fused AdamW)
        opt, impl = torch.optim.AdamW(groups, foreach=True, **kw), f"foreach (fused failed: {e})"

    def lr_lambda(step):
        if step < cfg.warmup_steps:
            return step / max(1, cfg.warmup_steps)
        progress = (step - cfg.warmup_steps) / max(1, cfg.total_steps - cfg.warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda), impl


def build_policy(cfg: BenchConfig, data: DeviceData, device) -> Policy:
    torch.manual_seed(0)
    with torch.device(device):
        policy = Policy(cfg, data.stats)
    policy.schedule = Schedule(K, device)
    return policy


def bench_train(cfg: BenchConfig, mode: str, data: DeviceData, device, args) -> dict:
    compiled, prec = TRAIN_MODES[mode]
    row = {"config": cfg.name, "mode": mode, "batch_size": args.batch_size or cfg.batch_size}
    b = row["batch_size"]
    policy = build_policy(cfg, data, device)
    policy.train()
    row["n_params"] = count_params(policy)
    params = [p for p in policy.parameters()]
    ema = [p.detach().clone() for p in params]
    opt, sched, row["adamw"] = make_optimizer(policy, cfg)
    keys = policy.image_keys + policy.lowdim_keys
    loss_fn = policy.loss
    if compiled:
        torch._dynamo.reset()
        loss_fn = torch.compile(policy.loss, mode=args.compile_mode)
        row["compile_mode"] = args.compile_mode
    step_count = [0]

    def step():
        batch = data.sample(keys, b)
        with autocast(prec, device):
            loss = loss_fn(batch)
        loss.backward()
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        decay = min(max(1.0 - (1.0 + step_count[0]) ** -0.75, 0.0), 0.9999)
        with torch.no_grad():
            torch._foreach_lerp_(ema, params, 1.0 - decay)
        step_count[0] += 1
        return loss

    with precision(prec, device):
        row.update(tf32_flags())
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        t0 = time.perf_counter()
        loss = step()
        sync(device)
        row["first_step_s"] = time.perf_counter() - t0  # includes compilation for compiled modes
        for _ in range(max(0, args.warmup - 1)):
            loss = step()
        if device.type == "cuda":  # one step under sync-debug mode: counts host syncs a step would do
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                torch.cuda.set_sync_debug_mode("warn")
                try:
                    loss = step()
                finally:
                    torch.cuda.set_sync_debug_mode("default")
            row["host_syncs_per_step"] = sum("synchroniz" in str(w.message) for w in caught)
        sync(device)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            loss = step()
        sync(device)
        wall = time.perf_counter() - t0
        busy_ms = gpu_busy_ms(step, args.gpu_busy, device) if args.gpu_busy and device.type == "cuda" else None
    row["timed_steps"] = args.steps
    row["ms_per_step"] = 1e3 * wall / args.steps
    row["samples_per_s"] = args.steps * b / wall
    if busy_ms is not None:
        row.update(gpu_busy_ms_per_step=busy_ms, gpu_busy_fraction=busy_ms / row["ms_per_step"])
    row["final_loss"] = loss.detach().item()
    if device.type == "cuda":
        row["max_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    del policy, opt, sched, ema, params, loss_fn
    return row


def gpu_busy_ms(step, n: int, device) -> float:
    """Device time (ms) per step that `n` profiled steps keep the GPU's kernels and copies busy: against the step's
    wall time, a fraction well under 1 means the eager step waits on the host (Python dispatch and launches)."""
    from torch.profiler import ProfilerActivity, profile

    sync(device)
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(n):
            step()
        sync(device)
    return sum(e.self_device_time_total for e in prof.key_averages()) / 1e3 / n


# ---------------------------------------------------------------------------------------------------------------
# Inference
# ---------------------------------------------------------------------------------------------------------------


def example_obs(policy: Policy, data: DeviceData, batch: int) -> dict:
    torch.manual_seed(1)
    return {
        k: v.clone()
        for k, v in data.sample(policy.image_keys + policy.lowdim_keys, batch).items()
        if k != "action"
    }


def make_predict(policy: Policy, obs: dict, method: str, n_steps: int, graph: bool, prec: str, device):
    """Returns call() -> executed actions as a host numpy array; obs stay on the device (static buffers)."""

    def run():
        with torch.no_grad(), autocast(prec, device):
            return policy.predict_action(obs, method, n_steps)

    if not graph:
        return lambda: run().float().cpu().numpy()
    s = torch.cuda.Stream(device)
    s.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(s):
        for _ in range(3):
            run()
    torch.cuda.current_stream(device).wait_stream(s)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = run()

    def call():
        g.replay()
        return out.float().cpu().numpy()

    call.graph = g  # keep alive
    return call


def time_calls(fn, n: int, device) -> np.ndarray:
    times = []
    for _ in range(n):
        sync(device)
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * np.asarray(times)


def bench_infer(cfg: BenchConfig, data: DeviceData, device, args) -> list[dict]:
    rows = []
    policy = build_policy(cfg, data, device).eval()
    n_params = count_params(policy)
    obs1 = example_obs(policy, data, 1)
    obs_b = example_obs(policy, data, args.eval_batch)
    for mode in args.infer_modes:
        graph, prec = INFER_MODES[mode]
        with precision(prec, device):
            flags = tf32_flags()
            jobs = [(s, 1, obs1) for s in args.samplers] + [("ddim16", args.eval_batch, obs_b)]
            for sampler, batch, obs in jobs:
                kind = "latency" if batch == 1 else "throughput"
                row = {
                    "config": cfg.name,
                    "mode": mode,
                    "kind": kind,
                    "sampler": sampler,
                    "batch_size": batch,
                    "n_params": n_params,
                    **flags,
                }
                try:
                    if graph and device.type != "cuda":
                        raise RuntimeError("CUDA graphs need a CUDA device")
                    method, n_steps = SAMPLERS[sampler]
                    t0 = time.perf_counter()
                    fn = make_predict(policy, obs, method, n_steps, graph, prec, device)
                    fn()
                    row["setup_s"] = time.perf_counter() - t0  # capture (+ warm-up calls) or one eager call
                    n = args.latency_calls if batch == 1 else args.throughput_calls
                    fn()
                    ms = time_calls(fn, n, device)
                    row.update(
                        calls=n,
                        p50_ms=float(np.percentile(ms, 50)),
                        p99_ms=float(np.percentile(ms, 99)),
                        mean_ms=float(ms.mean()),
                        min_ms=float(ms.min()),
                    )
                    if kind == "throughput":
                        row["sequences_per_s"] = batch * 1e3 / row["mean_ms"]
                        row["actions_per_s"] = row["sequences_per_s"] * TA  # executed actions (Ta per sequence)
                    del fn
                except Exception as e:  # noqa: BLE001
                    row["error"] = f"{type(e).__name__}: {e}"[:2000]
                    row["traceback"] = traceback.format_exc()[-3000:]
                rows.append(row)
                print(_fmt_infer(row), flush=True)
                gc.collect()
                if device.type == "cuda":
                    torch.cuda.empty_cache()
    del policy
    return rows


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------


def host_cpu() -> str:
    """The host processor's model name (Linux /proc/cpuinfo), else platform.processor()."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _fmt_train(r):
    if "error" in r:
        return f"{r['config']:30s} {r['mode']:14s} FAILED: {r['error'][:300]}"
    return (
        f"{r['config']:30s} {r['mode']:14s} batch {r['batch_size']:4d}  {r['ms_per_step']:9.2f} ms/step  "
        f"{r['samples_per_s']:9.0f} samples/s  first step {r['first_step_s']:.1f}s  loss {r['final_loss']:.3f}"
        + (
            f"  mem {r['max_memory_gib']:.1f} GiB  syncs {r.get('host_syncs_per_step')}"
            if "max_memory_gib" in r
            else ""
        )
        + (f"  GPU busy {r['gpu_busy_fraction']:.2f}" if "gpu_busy_fraction" in r else "")
    )


def _fmt_infer(r):
    head = f"{r['config']:30s} {r['mode']:14s} {r['sampler']:8s} b={r['batch_size']:<4d}"
    if "error" in r:
        return f"{head} FAILED: {r['error'][:300]}"
    extra = f"  {r['actions_per_s']:.0f} actions/s" if "actions_per_s" in r else ""
    return f"{head} p50 {r['p50_ms']:8.2f} ms  p99 {r['p99_ms']:8.2f} ms  setup {r['setup_s']:.1f}s{extra}"


def _csv(s):
    return [x for x in s.split(",") if x]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--configs", type=_csv, default=["pusht_keypoint_cnn", "pusht_image_cnn", "robomimic_two_view_image_cnn"]
    )
    p.add_argument("--modes", type=_csv, default=["eager_fp32", "bf16_autocast", "compile"])
    p.add_argument(
        "--infer_configs",
        type=_csv,
        default=["pusht_keypoint_cnn", "robomimic_two_view_image_cnn"],
        help="configs for the inference rows ('' for none)",
    )
    p.add_argument("--infer_modes", type=_csv, default=["eager_fp32", "cudagraph_fp32", "cudagraph_bf16"])
    p.add_argument("--samplers", type=_csv, default=["ddim16", "ddim10", "ddpm100"])
    p.add_argument("--device", default="cuda")
    p.add_argument("--steps", type=int, default=100, help="timed training steps per row")
    p.add_argument("--warmup", type=int, default=10, help="untimed steps first (the first one compiles)")
    p.add_argument("--batch_size", type=int, default=0, help="override every config's batch (0: config's)")
    p.add_argument("--data_steps", type=int, default=0, help="replay length (0: config's on CUDA, 600 on CPU)")
    p.add_argument("--latency_calls", type=int, default=50)
    p.add_argument("--throughput_calls", type=int, default=10)
    p.add_argument("--eval_batch", type=int, default=256)
    p.add_argument("--compile_mode", default="default")
    p.add_argument("--gpu_busy", type=int, default=0, help="profile N more steps per training row: GPU busy time")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    for name in args.configs + args.infer_configs:
        if name not in CONFIGS:
            p.error(f"unknown config {name!r}; choose from {', '.join(CONFIGS)}")
    for m in args.modes:
        if m not in TRAIN_MODES:
            p.error(f"unknown mode {m!r}; choose from {', '.join(TRAIN_MODES)}")
    for m in args.infer_modes:
        if m not in INFER_MODES:
            p.error(f"unknown inference mode {m!r}; choose from {', '.join(INFER_MODES)}")
    for s in args.samplers:
        if s not in SAMPLERS:
            p.error(f"unknown sampler {s!r}; choose from {', '.join(SAMPLERS)}")
    device = torch.device(args.device)

    result = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch_version": torch.__version__,
        "cuda_version": torch.version.cuda,
        "cudnn_version": torch.backends.cudnn.version() if device.type == "cuda" else None,
        "date": datetime.date.today().isoformat(),
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "default_tf32_flags": tf32_flags(),
        "host_cpu": host_cpu(),  # the eager modes dispatch from Python: the host can set their speed
        "host_cpu_count": os.cpu_count(),
        "horizons": {"To": TO, "Ta": TA, "Tp": TP, "K": K},
        "train_rows": [],
        "infer_rows": [],
    }

    def save():
        if args.out:
            Path(args.out).write_text(json.dumps(result, indent=2))

    for name in dict.fromkeys(args.configs + args.infer_configs):
        cfg = CONFIGS[name]
        n = args.data_steps or (cfg.n_steps if device.type == "cuda" else 600)
        data = DeviceData(cfg, device, n)
        if name in args.configs:
            for mode in args.modes:
                try:
                    row = bench_train(cfg, mode, data, device, args)
                except Exception as e:  # noqa: BLE001
                    row = {
                        "config": name,
                        "mode": mode,
                        "error": f"{type(e).__name__}: {e}"[:2000],
                        "traceback": traceback.format_exc()[-3000:],
                    }
                result["train_rows"].append(row)
                print(_fmt_train(row), flush=True)
                gc.collect()
                if device.type == "cuda":
                    torch.cuda.empty_cache()
                save()
        if name in args.infer_configs:
            torch._dynamo.reset()
            result["infer_rows"] += bench_infer(cfg, data, device, args)
            save()
        del data
        gc.collect()
    save()


if __name__ == "__main__":
    main()
