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

from dp_jax import config_blocks, robomimic_config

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

    # crop_shape is unused (no images); present so every task's config has the same keys
    c.policy = config_blocks.policy(
        "unet", image_keys=(), lowdim_keys=("obs",), crop_shape=(84, 84), p_drop_attn=0.3
    )
    c.diffusion = config_blocks.diffusion()  # the paper's CNN samples with DDPM, 100 steps: cheap on a GPU
    c.optim = config_blocks.optim("unet")
    c.ema = config_blocks.ema()
    c.train = config_blocks.train(batch_size=256, num_steps=30_000)
    # 10 s at 10 Hz (LiftConfig.max_steps); the expert lifts within ~50. The video is envs/lift_mjx/render.py's.
    c.eval = config_blocks.evaluation(num_episodes=500, max_steps=100, at_end=True)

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
