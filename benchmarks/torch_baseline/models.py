"""PyTorch implementations of the Diffusion Policy networks that dp_jax trains, for a same-GPU speed baseline.

Written from the architecture description in docs/method.md and dp_jax's Flax modules (dp_jax/models/*.py), in
PyTorch's native layouts (sequences (B, C, T), images (B, C, H, W)). Parameter counts equal dp_jax's exactly
(tests/test_torch_baseline.py checks them). Initialization is PyTorch's default (the reference's); dp_jax
matches it for the U-Net weights but zeros its biases, which does not matter for speed.

  ConditionalUnet1D      the CNN denoiser (FiLM, cond_predict_scale=True)
  ResNet18Encoder        one camera view -> 64 features (GroupNorm(C//16), SpatialSoftmax(32) -> Linear(64, 64))
  TransformerDenoiser    the time-series diffusion transformer (minGPT-style, pre-LN decoder)
  Schedule / ddim_step / ddpm_step / add_noise   the sampler arithmetic of dp_jax.diffusion, in float32
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# ---------------------------------------------------------------------------------------------------------------
# Diffusion step embedding
# ---------------------------------------------------------------------------------------------------------------


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) steps -> (B, dim) float32: concat(sin(t f), cos(t f)), f_i = exp(-i log(10000) / (dim/2 - 1))."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
    args = t.to(torch.float32)[:, None] * freqs[None, :]
    return torch.cat([args.sin(), args.cos()], dim=-1)


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return sinusoidal_embedding(t, self.dim)


# ---------------------------------------------------------------------------------------------------------------
# CNN denoiser: ConditionalUnet1D
# ---------------------------------------------------------------------------------------------------------------


class Conv1dBlock(nn.Module):
    """Conv1d(k, padding k//2) -> GroupNorm(n_groups) -> Mish. (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Conv1dBlock -> FiLM(cond) -> Conv1dBlock, plus residual (1x1 conv when channels change).

    FiLM: Mish -> Linear(cond_dim, 2 C) -> h * scale + bias, broadcast over time.
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int = 3, n_groups: int = 8):
        super().__init__()
        self.out_channels = c_out
        self.blocks = nn.ModuleList(
            [Conv1dBlock(c_in, c_out, kernel_size, n_groups), Conv1dBlock(c_out, c_out, kernel_size, n_groups)]
        )
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.blocks[0](x)
        film = self.cond_encoder(cond).unsqueeze(-1)  # (B, 2C, 1)
        scale, bias = film[:, : self.out_channels], film[:, self.out_channels :]
        h = scale * h + bias
        h = self.blocks[1](h)
        return h + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """FiLM-conditioned 1-D U-Net over the action horizon (the reference layout, as dp_jax builds it).

    Down level i: two residual blocks, then Conv1d(k3, s2, p1) except at the deepest level. Mid: two residual
    blocks. Up levels (channels down_dims[-2] .. down_dims[0]): concat skip, two residual blocks,
    ConvTranspose1d(k4, s2, p1) at every up level. Head: Conv1dBlock -> 1x1 conv.

    forward(sample (B, T, Da), timestep (B,) or scalar, global_cond (B, C)) -> (B, T, Da).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims=(256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        diffusion_step_embed_dim: int = 256,
    ):
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        cond_dim = dsed + global_cond_dim
        all_dims = [input_dim, *down_dims]
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        self.n_down = len(down_dims) - 1

        def res(ci, co):
            return ConditionalResidualBlock1D(ci, co, cond_dim, kernel_size, n_groups)

        self.down_modules = nn.ModuleList()
        for i, (ci, co) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList([res(ci, co), res(co, co), nn.Identity() if last else nn.Conv1d(co, co, 3, 2, 1)])
            )
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up_modules = nn.ModuleList()
        for ci, co in reversed(in_out[1:]):  # (co=deeper channels, ci=shallower)
            self.up_modules.append(
                nn.ModuleList([res(2 * co, ci), res(ci, ci), nn.ConvTranspose1d(ci, ci, 4, 2, 1)])
            )
        self.final_conv = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], input_dim, 1)
        )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        b, horizon, _ = sample.shape
        if horizon % (2**self.n_down):
            raise ValueError(f"horizon {horizon} must be divisible by {2**self.n_down}")
        timestep = torch.as_tensor(timestep, device=sample.device)
        if timestep.ndim == 0:
            timestep = timestep.expand(b)
        cond = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        x = sample.transpose(1, 2)  # (B, Da, T)
        skips = []
        for res0, res1, down in self.down_modules:
            x = res1(res0(x, cond), cond)
            skips.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, cond)
        for res0, res1, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res1(res0(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)


# ---------------------------------------------------------------------------------------------------------------
# Vision encoder: ResNet-18 with GroupNorm and SpatialSoftmax
# ---------------------------------------------------------------------------------------------------------------


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(c // 16, c)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class SpatialSoftmax(nn.Module):
    """1x1 conv to K keypoint maps, softmax over H*W (float32), expected (x, y) on a [-1, 1] mesh -> (B, K, 2)."""

    def __init__(self, c_in: int, num_keypoints: int = 32, feature_hw: tuple[int, int] | None = None):
        super().__init__()
        self.keypoint_conv = nn.Conv2d(c_in, num_keypoints, 1)
        # With the feature-map size known up front the mesh is a buffer; otherwise it is rebuilt per call.
        self.register_buffer(
            "mesh", None if feature_hw is None else self._make_mesh(*feature_hw), persistent=False
        )

    @staticmethod
    def _make_mesh(h: int, w: int, device=None) -> torch.Tensor:
        """(H*W, 2) positions (x, y): x = linspace(-1, 1, W) along the width, y = linspace(-1, 1, H)."""
        pos_y, pos_x = torch.meshgrid(
            torch.linspace(-1.0, 1.0, h, device=device), torch.linspace(-1.0, 1.0, w, device=device), indexing="ij"
        )
        return torch.stack([pos_x.reshape(-1), pos_y.reshape(-1)], dim=-1)

    def _mesh(self, h: int, w: int, device) -> torch.Tensor:
        if self.mesh is not None and self.mesh.shape[0] == h * w:
            return self.mesh
        return self._make_mesh(h, w, device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits = self.keypoint_conv(x)
        b, k, h, w = logits.shape
        # Softmax and expectation in float32 even under autocast (as dp_jax does under bfloat16).
        with torch.autocast(x.device.type, enabled=False):
            attention = torch.softmax(logits.float().reshape(b, k, h * w), dim=-1)  # (B, K, HW)
            return attention @ self._mesh(h, w, x.device)  # (B, K, 2)


class ResNet18Encoder(nn.Module):
    """(B, 3, H, W) images in [-1, 1] -> (B, 64) features. ~11.2M parameters."""

    def __init__(self, num_keypoints: int = 32, feature_dim: int = 64, image_hw: tuple[int, int] | None = None):
        super().__init__()
        feature_hw = None
        if image_hw is not None:  # stem conv, max pool and three stride-2 stages each map n -> (n - 1) // 2 + 1
            feature_hw = tuple(image_hw)
            for _ in range(5):
                feature_hw = tuple((n - 1) // 2 + 1 for n in feature_hw)
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), _gn(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        layers = []
        c_in = 64
        for c_out, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers += [BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        self.spatial_softmax = SpatialSoftmax(512, num_keypoints, feature_hw)
        self.out = nn.Linear(2 * num_keypoints, feature_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        kp = self.spatial_softmax(self.layers(self.stem(images)))
        return self.out(kp.reshape(kp.shape[0], -1))  # (B, 2K) ordered x0, y0, x1, y1, ...


# ---------------------------------------------------------------------------------------------------------------
# Transformer denoiser
# ---------------------------------------------------------------------------------------------------------------


class TransformerDenoiser(nn.Module):
    """minGPT-style time-series diffusion transformer, as dp_jax.models.transformer builds it.

    Memory = MLP([sinusoidal step token, Linear(cond) per obs step] + pos emb); action tokens Linear(Da) + pos emb;
    n_layer pre-LN TransformerDecoderLayers (GELU, 4x FFN) with causal self-attention and the memory mask
    (action t sees cond token s iff t >= s - 1); final LayerNorm + Linear head. Weights N(0, 0.02), biases 0.

    forward(sample (B, T, Da), timestep (B,), cond (B, To, Dc)) -> (B, T, Da).
    """

    def __init__(
        self,
        input_dim: int,
        cond_dim: int,
        horizon: int,
        n_obs_steps: int,
        n_layer: int = 8,
        n_head: int = 4,
        n_emb: int = 256,
        p_drop_emb: float = 0.0,
        p_drop_attn: float = 0.3,
        causal_attn: bool = True,
    ):
        super().__init__()
        n_cond = 1 + n_obs_steps
        self.n_emb = n_emb
        self.input_emb = nn.Linear(input_dim, n_emb)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, n_emb))
        self.cond_obs_emb = nn.Linear(cond_dim, n_emb)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, n_cond, n_emb))
        self.drop = nn.Dropout(p_drop_emb)
        self.encoder = nn.Sequential(nn.Linear(n_emb, 4 * n_emb), nn.Mish(), nn.Linear(4 * n_emb, n_emb))
        layer = nn.TransformerDecoderLayer(
            n_emb, n_head, 4 * n_emb, p_drop_attn, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, n_layer)
        self.ln_f = nn.LayerNorm(n_emb)
        self.head = nn.Linear(n_emb, input_dim)
        if causal_attn:
            t = torch.arange(horizon)[:, None]
            # float masks: 0 where allowed, -inf where not (torch's additive convention)
            tgt = torch.zeros(horizon, horizon).masked_fill(~(t >= torch.arange(horizon)[None, :]), float("-inf"))
            mem = torch.zeros(horizon, n_cond).masked_fill(
                ~(t >= torch.arange(n_cond)[None, :] - 1), float("-inf")
            )
            self.register_buffer("tgt_mask", tgt, persistent=False)
            self.register_buffer("memory_mask", mem, persistent=False)
        else:
            self.tgt_mask = self.memory_mask = None
        self.apply(self._init)
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.cond_pos_emb, std=0.02)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.MultiheadAttention):
            nn.init.normal_(m.in_proj_weight, std=0.02)
            nn.init.zeros_(m.in_proj_bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        b = sample.shape[0]
        timestep = torch.as_tensor(timestep, device=sample.device)
        if timestep.ndim == 0:
            timestep = timestep.expand(b)
        step_token = sinusoidal_embedding(timestep, self.n_emb)[:, None, :].to(self.input_emb.weight.dtype)
        memory = torch.cat([step_token, self.cond_obs_emb(cond)], dim=1) + self.cond_pos_emb
        memory = self.encoder(self.drop(memory))
        x = self.drop(self.input_emb(sample) + self.pos_emb)
        # tgt_is_causal states what torch would otherwise check at every call (tgt_mask is the causal mask): the
        # check is a Tensor.item() that syncs the host and breaks torch.compile's graph.
        causal = self.tgt_mask is not None
        x = self.decoder(x, memory, tgt_mask=self.tgt_mask, memory_mask=self.memory_mask, tgt_is_causal=causal)
        return self.head(self.ln_f(x))

    def param_groups(self, weight_decay: float) -> list[dict]:
        """The reference's AdamW groups: decay Linear/attention weights; not biases, LayerNorms, pos embeddings."""
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            is_weight = name.endswith("weight") or name.endswith("in_proj_weight")
            is_norm = ".norm" in name or name.startswith("ln_f")
            (decay if is_weight and not is_norm else no_decay).append(p)
        return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


# ---------------------------------------------------------------------------------------------------------------
# Noise schedule and samplers (float32 arithmetic of dp_jax.diffusion)
# ---------------------------------------------------------------------------------------------------------------


def alphas_cumprod_cosine(num_train_steps: int = 100) -> np.ndarray:
    """squaredcos_cap_v2: betas from the iDDPM cosine (s = 0.008) capped at 0.999; cumprod in float64."""
    f = lambda s: np.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    i = np.arange(num_train_steps, dtype=np.float64)
    betas = np.minimum(1.0 - f((i + 1) / num_train_steps) / f(i / num_train_steps), 0.999)
    return np.cumprod(1.0 - betas)


class Schedule:
    """alphas_cumprod (float32, on device) plus the "leading" inference timesteps of dp_jax.diffusion."""

    def __init__(self, num_train_steps: int = 100, device="cpu"):
        self.num_train_steps = num_train_steps
        self.alphas_cumprod = torch.tensor(
            alphas_cumprod_cosine(num_train_steps), dtype=torch.float32, device=device
        )
        self.one = torch.ones((), dtype=torch.float32, device=device)

    def abar(self, t: int) -> torch.Tensor:
        """0-dim float32 device tensor; 1 for t < 0 (set_alpha_to_one). No host sync."""
        return self.alphas_cumprod[t] if t >= 0 else self.one

    def timesteps(self, n: int) -> list[tuple[int, int]]:
        ratio = self.num_train_steps // n
        ts = (np.arange(n) * ratio)[::-1]
        return [(int(t), int(t) - ratio) for t in ts]


def add_noise(
    alphas_cumprod: torch.Tensor, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    abar = alphas_cumprod[t].view(-1, *([1] * (x0.ndim - 1)))
    return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise


def _x0_hat(abar_t, eps, x_t, clip_sample):
    x0 = (x_t - (1.0 - abar_t).sqrt() * eps) / abar_t.sqrt()
    return x0.clamp(-1.0, 1.0) if clip_sample else x0


def ddim_step(abar_t, abar_prev, eps, x_t, clip_sample: bool = True):
    """Deterministic DDIM (eta 0): sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev) eps. float32."""
    eps, x_t = eps.float(), x_t.float()
    x0 = _x0_hat(abar_t, eps, x_t, clip_sample)
    return abar_prev.sqrt() * x0 + (1.0 - abar_prev).sqrt() * eps


def ddpm_step(abar_t, abar_prev, eps, x_t, z, add_variance: bool, clip_sample: bool = True):
    """Ancestral DDPM step, fixed_small variance (clamped at 1e-20); z ~ N(0, I) added iff add_variance (t > 0)."""
    eps, x_t = eps.float(), x_t.float()
    x0 = _x0_hat(abar_t, eps, x_t, clip_sample)
    beta_t, beta_prev = 1.0 - abar_t, 1.0 - abar_prev
    alpha = abar_t / abar_prev
    mean = (abar_prev.sqrt() * (1.0 - alpha) / beta_t) * x0 + (alpha.sqrt() * beta_prev / beta_t) * x_t
    if not add_variance:
        return mean
    var = torch.clamp(beta_prev / beta_t * (1.0 - alpha), min=1e-20)
    return mean + var.sqrt() * z


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
