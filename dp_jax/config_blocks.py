"""The config blocks every task shares: denoisers, noise schedule, optimizer, EMA, training loop and evaluation.

Each task's config (configs/pusht.py, configs/lift.py, dp_jax/robomimic_config.py) builds its ConfigDict from these
and then sets what is its own, so every task has the same keys and takes the same command-line overrides
(``--config.train.num_devices=4`` works for Square as for Push-T). The numbers are the Diffusion Policy paper's.
"""

from __future__ import annotations

from collections.abc import Sequence

import ml_collections


def policy(
    backbone: str,
    image_keys: Sequence[str],
    lowdim_keys: Sequence[str],
    crop_shape: tuple[int, int],
    p_drop_attn: float,
) -> ml_collections.ConfigDict:
    """The policy block: ``backbone`` "unet" or "transformer"; the U-Net is the paper's image one (down_dims
    512/1024/2048, 128-dim step embedding) when there are image keys, else its low-dim one (256/512/1024, 256).
    ``crop_shape`` (H, W) in pixels: random crops in training, the center crop in evaluation."""
    image = bool(image_keys)
    p = ml_collections.ConfigDict()
    p.backbone = backbone
    p.image_keys = tuple(image_keys)
    p.lowdim_keys = tuple(lowdim_keys)
    p.crop_shape = crop_shape
    p.unet = ml_collections.ConfigDict()
    p.unet.down_dims = (512, 1024, 2048) if image else (256, 512, 1024)
    p.unet.kernel_size = 5
    p.unet.n_groups = 8
    p.unet.diffusion_step_embed_dim = 128 if image else 256
    # How the U-Net's convolutions become GEMMs ("im2col" or "shift_add", dp_jax.models.unet1d.correlate1d): the
    # same arithmetic, different GPU kernels. On an H100 shift_add made the bf16 two-view policy call 9% faster and
    # the int8 one and the training step no faster (benchmarks/NOTES.md, session 28).
    p.unet.conv_impl = "im2col"
    # GroupNorm + Mish's gradient: "flax" (autodiff) or "dot_sums" (its per-channel sums as matrix products,
    # dp_jax.models.unet1d.group_norm_act; the same parameters). On an H200 the block backward alone was 2.5x
    # faster at 4096 rows, and in the bf16 training scan the Push-T keypoint step 1.29x (4.11 -> 3.17 ms) and the
    # image step 1.02x (benchmarks/NOTES.md, session 36).
    p.unet.norm_impl = "dot_sums"
    p.transformer = ml_collections.ConfigDict()
    p.transformer.n_layer = 8
    p.transformer.n_head = 4
    p.transformer.n_emb = 256
    p.transformer.p_drop_emb = 0.0
    p.transformer.p_drop_attn = p_drop_attn
    # LayerNorm's gradient: "flax" (autodiff) or "dot_sums" (its scale and bias sums as matrix products,
    # dp_jax.models.transformer.layer_norm; the same parameters). On an H200 the bf16 keypoint transformer step in
    # its training scan 1.61x faster (5.17 -> 3.21 ms; benchmarks/NOTES.md, session 36).
    p.transformer.norm_impl = "dot_sums"
    p.transformer.causal_attn = True
    # The ResNets' GroupNorm gradient: "flax" (autodiff) or "dot_sums" (dp_jax.models.unet1d.group_norm_act, as the
    # U-Net's; the same parameters). The Push-T image step on an H200: 7.40 against 7.23 ms for flax (0.98x;
    # benchmarks/NOTES.md, session 37).
    p.encoder_norm_impl = "flax"
    # How the ResNets' convolutions run: "xla" (convolution ops: cuDNN on a GPU) or "im2col" (one matrix product
    # each, dp_jax.models.vision.Im2colConv; the same parameters).
    p.encoder_conv_impl = "xla"
    p.compute_dtype = "float32"  # or "bfloat16": bf16 compute, fp32 master weights and EMA
    return p


def diffusion() -> ml_collections.ConfigDict:
    """100 training timesteps on the squared-cosine schedule; DDPM sampling with all 100 steps."""
    d = ml_collections.ConfigDict()
    d.num_train_steps = 100
    d.beta_schedule = "squaredcos_cap_v2"
    d.clip_sample = True
    d.sampler = "ddpm"  # or "ddim"
    d.num_inference_steps = 100
    return d


def optim(backbone: str, transformer_weight_decay: float = 1e-3) -> ml_collections.ConfigDict:
    """AdamW at lr 1e-4 after a linear warmup: betas (0.95, 0.999), weight decay 1e-6 and 500 warmup steps for the
    U-Net; betas (0.9, 0.95), ``transformer_weight_decay`` and 1000 warmup steps for the transformer."""
    o = ml_collections.ConfigDict()
    o.learning_rate = 1e-4
    if backbone == "unet":
        o.b1, o.b2 = 0.95, 0.999
        o.weight_decay = 1e-6
        o.warmup_steps = 500
    else:
        o.b1, o.b2 = 0.9, 0.95
        o.weight_decay = transformer_weight_decay
        o.warmup_steps = 1000
    o.eps = 1e-8
    o.mu_dtype = "float32"  # AdamW's first moment; "bfloat16" halves its bytes
    return o


def ema() -> ml_collections.ConfigDict:
    """The weights' exponential moving average, with the reference's warmup of the decay."""
    e = ml_collections.ConfigDict()
    e.power = 0.75
    e.max_decay = 0.9999
    e.every = 1  # optimizer steps per EMA update (training.update_ema); must divide train.steps_per_call
    return e


def train(batch_size: int, num_steps: int, checkpoint_every: int = 5_000) -> ml_collections.ConfigDict:
    """The training loop: ``batch_size`` windows per optimizer step (over all devices), ``num_steps`` steps."""
    t = ml_collections.ConfigDict()
    t.batch_size = batch_size
    t.num_steps = num_steps
    t.steps_per_call = 50  # optimizer steps per compiled call
    t.num_devices = 0  # devices of the data-parallel mesh; 0: all (every process's, under jax.distributed)
    t.shard_params = False  # True: parameters, EMA and optimizer moments split over devices (FSDP-style)
    t.log_every = 500
    t.checkpoint_every = checkpoint_every
    t.max_checkpoints = 2
    t.time_limit_s = 0.0  # > 0: checkpoint and stop after this many seconds (resume to go on)
    return t


def evaluation(num_episodes: int, max_steps: int, at_end: bool) -> ml_collections.ConfigDict:
    """Rollouts: ``num_episodes`` episodes from test seeds 100000, 100001, ..., each at most ``max_steps`` control
    steps; ``at_end``: roll out the final policy when training ends."""
    v = ml_collections.ConfigDict()
    v.every_steps = 0  # periodic rollouts during training; 0 disables
    v.envs = ()  # simulators for those rollouts; () = the task's default (see dp_jax.evaluate.ENVS)
    v.at_end = at_end
    v.num_episodes = num_episodes
    v.first_seed = 100_000
    v.max_steps = max_steps
    v.video_episodes = 4  # episodes in the rollout video
    return v
