"""Lift in MJX (envs/lift_mjx) from the scripted expert's demonstrations: the embedded default task.

Needs no data: on first use the training loop generates ``dataset.n_demos`` expert demos
(``envs.lift_mjx.task.ensure_demos``) at ``dataset.path`` (relative to the working directory) and reuses them after.

Variants (``--config=configs/lift.py:<variant>``):
  state  low-dim state (20-dim obs), the paper's CNN (U-Net 256/512/1024), DDPM 100 steps; sized for a GPU
         (30k steps: ~3.5 min of training on an H200 at the Push-T keypoint rate, 6.9 ms/step)  (default)
  cpu    a small U-Net (32/64/128) for a 2-core CPU: about 10 min with demo generation and evaluation
         (the README's first command)
  smoke  tiny, for tests: a handful of steps on a few demos
  robomimic_<v>  robomimic Lift in robosuite instead of MJX, with <v> one of dp_jax/robomimic_config.py's variants
         (robomimic_image, robomimic_lowdim, robomimic_lowdim_transformer_mh, ...)

Observation ``obs`` = eef_pos 3, eef_rot6d 6, gripper_width 1, cube_pos 3, cube_quat 4, eef_to_cube 3 (raw units);
action = absolute TCP position 3 (m) + rot6d 6 + gripper 1, as robomimic's abs-action Lift. Both are min-max
normalized per dimension over the demos. Evaluation: ``eval.num_episodes`` resets from test seeds
``eval.first_seed + i``, ``eval.max_steps`` control steps at 10 Hz; an episode succeeds if the cube is lifted 4 cm at
any step (mean score = success rate).
"""

import ml_collections

from dp_jax import robomimic_config

VARIANTS = ("state", "cpu", "smoke") + robomimic_config.variants("robomimic_")


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    variant = variant or "state"
    if variant.startswith("robomimic_") and variant in VARIANTS:
        return robomimic_config.make_config("lift", variant.removeprefix("robomimic_"))
    if variant not in VARIANTS:
        raise ValueError(f"configs/lift.py: unknown variant {variant!r} (choose from {', '.join(VARIANTS)})")

    c = ml_collections.ConfigDict()
    c.task = "lift_mjx"
    c.obs_type = "state"
    c.seed = 0

    c.dataset = ml_collections.ConfigDict()
    c.dataset.n_demos = 200  # successful expert episodes (robomimic Lift "ph" has 200)
    c.dataset.seed = 0  # PRNG seed of the demos' resets and expert randomisation (used when generating)
    # Generated on first use; the default name follows n_demos (--config.dataset.n_demos=100 -> lift_100.zarr).
    c.dataset.path = (
        ml_collections.FieldReference("data/lift_mjx/lift_") + c.dataset.get_ref("n_demos").to_str() + ".zarr"
    )
    c.dataset.format = "zarr"  # the generated demos; other formats are for datasets of recorded demonstrations
    c.dataset.val_ratio = 0.02
    c.dataset.max_train_episodes = 0  # 0: all episodes
    c.dataset.split_seed = 42

    c.horizon = 16  # Tp: predicted actions
    c.n_obs_steps = 2  # To
    c.n_action_steps = 8  # Ta: executed actions

    c.policy = ml_collections.ConfigDict()
    c.policy.backbone = "unet"
    c.policy.image_keys = ()
    c.policy.lowdim_keys = ("obs",)
    c.policy.crop_shape = (84, 84)  # unused (no images); present so every task's config has the same keys
    c.policy.unet = ml_collections.ConfigDict()
    c.policy.unet.down_dims = (256, 512, 1024)
    c.policy.unet.kernel_size = 5
    c.policy.unet.n_groups = 8
    c.policy.unet.diffusion_step_embed_dim = 256
    c.policy.unet.conv_impl = "im2col"  # or "shift_add" (configs/pusht.py says when it is faster)
    c.policy.transformer = ml_collections.ConfigDict()
    c.policy.transformer.n_layer = 8
    c.policy.transformer.n_head = 4
    c.policy.transformer.n_emb = 256
    c.policy.transformer.p_drop_emb = 0.0
    c.policy.transformer.p_drop_attn = 0.3
    c.policy.transformer.causal_attn = True
    c.policy.compute_dtype = "float32"  # or "bfloat16"

    c.diffusion = ml_collections.ConfigDict()
    c.diffusion.num_train_steps = 100
    c.diffusion.beta_schedule = "squaredcos_cap_v2"
    c.diffusion.clip_sample = True
    # The paper's CNN samples with DDPM, 100 steps; 500 episodes x 13 policy calls is cheap on a GPU.
    c.diffusion.sampler = "ddpm"
    c.diffusion.num_inference_steps = 100

    c.optim = ml_collections.ConfigDict()
    c.optim.learning_rate = 1e-4
    c.optim.b1, c.optim.b2 = 0.95, 0.999
    c.optim.weight_decay = 1e-6
    c.optim.warmup_steps = 500
    c.optim.eps = 1e-8
    c.optim.mu_dtype = "float32"  # AdamW's first moment; "bfloat16" halves its bytes

    c.ema = ml_collections.ConfigDict()
    c.ema.power = 0.75
    c.ema.max_decay = 0.9999
    c.ema.every = 1  # optimizer steps per EMA update (training.update_ema); must divide train.steps_per_call

    c.train = ml_collections.ConfigDict()
    c.train.batch_size = 256
    c.train.num_steps = 30_000
    c.train.steps_per_call = 50  # optimizer steps per compiled call
    c.train.num_devices = 0  # devices of the data-parallel mesh; 0: all (every process's, under jax.distributed)
    c.train.shard_params = False  # True: parameters, EMA and optimizer moments split over devices (FSDP-style)
    c.train.log_every = 500
    c.train.checkpoint_every = 5_000
    c.train.max_checkpoints = 2
    c.train.time_limit_s = 0.0  # > 0: checkpoint and stop after this many seconds (resume to go on)

    c.eval = ml_collections.ConfigDict()
    c.eval.every_steps = 0  # periodic rollouts during training; 0 disables
    c.eval.envs = ()  # simulators for those rollouts; () = the task's default (see dp_jax.evaluate.ENVS)
    c.eval.at_end = True  # roll out the final policy when training ends
    c.eval.num_episodes = 500
    c.eval.first_seed = 100_000
    c.eval.max_steps = 100  # 10 s at 10 Hz (LiftConfig.max_steps); the expert lifts within ~50
    c.eval.video_episodes = 4  # rollouts.mp4 from envs/lift_mjx/render.py (no OpenGL needed)

    if variant == "cpu":
        # Sized for a 2-core CPU. Measured there (2026-12-13): demos 56 s, training ~17 steps/s after a ~40 s
        # compile; 4,000 steps lifted the cube in 18/32 episodes (56%). The small network takes a 10x larger
        # learning rate than the paper's (1e-4 left the loss at 0.36 after 2,000 steps; 1e-3 reaches 0.03).
        c.dataset.n_demos = 100
        c.dataset.val_ratio = 0.0
        c.policy.unet.down_dims = (32, 64, 128)
        c.policy.unet.diffusion_step_embed_dim = 32
        c.diffusion.sampler = "ddim"
        c.diffusion.num_inference_steps = 10
        c.optim.learning_rate = 1e-3
        c.optim.warmup_steps = 200
        c.train.batch_size = 64
        c.train.num_steps = 6000
        c.train.steps_per_call = 50
        c.train.log_every = 500
        c.train.checkpoint_every = 2000
        c.eval.num_episodes = 64
        c.eval.max_steps = 80
    elif variant == "smoke":
        c.dataset.n_demos = 4
        c.dataset.val_ratio = 0.0
        c.policy.unet.down_dims = (16, 32, 64)
        c.policy.unet.diffusion_step_embed_dim = 16
        c.diffusion.sampler = "ddim"
        c.diffusion.num_inference_steps = 2
        c.train.batch_size = 8
        c.train.num_steps = 10
        c.train.steps_per_call = 5
        c.train.log_every = 5
        c.train.checkpoint_every = 10
        c.optim.warmup_steps = 2
        c.eval.num_episodes = 2
        c.eval.max_steps = 16
        c.eval.video_episodes = 1
    return c
