"""Configs of the robomimic tasks (Lift, Can, Square), shared by configs/square.py, configs/can.py, configs/lift.py.

A variant is ``<obs>[_transformer][_mh]``: obs ``image`` (two 84x84 views, agentview and eye-in-hand, one ResNet-18
each, random 76x76 crops, plus eef pose and gripper) or ``lowdim`` (object state, eef pose, gripper); the CNN
(U-Net) denoiser unless ``_transformer``; the proficient-human (ph) demos unless ``_mh`` (multi-human). ``smoke`` and
``smoke_image`` are tiny networks for tests (their dataset path is set by the caller).

Hyperparameters are the Diffusion Policy paper's robomimic ones: To=2, Ta=8, Tp=16, absolute actions as
pos + rot6d + gripper (10 dims) with only positions normalized, AdamW lr 1e-4, batch 64 (image) / 256 (lowdim),
U-Net down_dims 512/1024/2048 with step embedding 128 (image) or 256/512/1024 with 256 (lowdim), DDPM 100 steps.
Evaluation: robosuite (``dp_jax.evaluate --env=robosuite``), 50 test inits from seed 100000, 400 control steps at
20 Hz for ph and 500 for mh; success rate.
"""

from __future__ import annotations

import ml_collections

from dp_jax import config_blocks
from dp_jax.data.robomimic import abs_action_identity_dims

# task -> (robosuite env name, object-state dims)
TASKS = {"lift": ("Lift", 10), "can": ("PickPlaceCan", 14), "square": ("NutAssemblySquare", 14)}
IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
ROBOT_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
DATA_HINT = (
    "robomimic datasets come from https://robomimic.github.io (Diffusion Policy's abs-action copies: "
    "image_abs.hdf5 / low_dim_abs.hdf5 under data/robomimic/<task>/<ph|mh>/); pass --config.dataset.path=<file>"
)
# Tasks with a scripted robosuite expert (envs/robosuite_expert.py), and the hint's addition for them.
SCRIPTED_TASKS = ("lift", "square")
SCRIPTED_HINT = (
    ", or write scripted demos: python tools/make_demos.py --task={task} --n=200 --out=<file> [--images] "
    "(robosuite 1.5: python -m envs.robosuite_setup)"
)


def data_hint(task: str) -> str:
    """Where the robomimic dataset of ``task`` comes from (one line, for a missing-dataset error)."""
    return DATA_HINT + (SCRIPTED_HINT.format(task=task) if task in SCRIPTED_TASKS else "")


def variants(prefix: str = "") -> tuple[str, ...]:
    names = [
        f"{obs}{bb}{kind}" for obs in ("image", "lowdim") for bb in ("", "_transformer") for kind in ("", "_mh")
    ]
    return tuple(prefix + n for n in names + ["smoke", "smoke_image"])


def make_config(task: str, variant: str) -> ml_collections.ConfigDict:
    """The config of robomimic ``task`` (lift | can | square) for ``variant`` (see the module docstring)."""
    if variant not in variants():
        raise ValueError(f"{task}: unknown variant {variant!r} (choose from {', '.join(variants())})")
    env_name, _ = TASKS[task]
    smoke = variant.startswith("smoke")
    obs_type = "image" if "image" in variant else "lowdim"
    backbone = "transformer" if "transformer" in variant else "unet"
    kind = "mh" if variant.endswith("_mh") else "ph"
    image = obs_type == "image"

    c = ml_collections.ConfigDict()
    c.task = task
    c.obs_type = obs_type
    c.seed = 0

    c.dataset = ml_collections.ConfigDict()
    c.dataset.format = "robomimic"
    c.dataset.kind = kind
    c.dataset.path = f"data/robomimic/{task}/{kind}/{'image' if image else 'low_dim'}_abs.hdf5"
    c.dataset.action_key = "actions"  # Diffusion Policy's *_abs.hdf5 files hold absolute actions there
    c.dataset.abs_action = True  # 7-dim pos + axis-angle + gripper -> 10-dim pos + rot6d + gripper
    c.dataset.filter_key = ""  # "" = every demo; else a robomimic mask/<key> (train, valid, ...)
    c.dataset.image_size = 84
    # Dims the normalizer leaves as is (scale 1, offset 0): the action's rotation and gripper, the eef quaternion.
    c.dataset.identity_dims = ml_collections.ConfigDict(
        {"action": list(abs_action_identity_dims(1)), "robot0_eef_quat": [0, 1, 2, 3]}
    )
    c.dataset.val_ratio = 0.02
    c.dataset.max_train_episodes = 0  # 0: all episodes
    c.dataset.split_seed = 42

    c.horizon = 16  # Tp
    c.n_obs_steps = 2  # To
    c.n_action_steps = 8  # Ta

    c.policy = config_blocks.policy(
        backbone,
        image_keys=IMAGE_KEYS if image else (),
        lowdim_keys=ROBOT_KEYS if image else ("object",) + ROBOT_KEYS,
        crop_shape=(76, 76),
        p_drop_attn=0.3,
    )
    c.diffusion = config_blocks.diffusion()
    c.optim = config_blocks.optim(backbone)
    c.ema = config_blocks.ema()
    # The paper trains far longer (3000 epochs for image, ~1.4M steps on Square ph); raise for paper-length runs.
    c.train = config_blocks.train(
        batch_size=64 if image else 256, num_steps=200_000 if image else 100_000, checkpoint_every=10_000
    )
    c.eval = config_blocks.evaluation(num_episodes=50, max_steps=500 if kind == "mh" else 400, at_end=True)
    c.eval.robosuite = ml_collections.ConfigDict()
    c.eval.robosuite.env_name = env_name
    c.eval.robosuite.robots = ("Panda",)
    c.eval.robosuite.control_freq = 20
    c.eval.robosuite.n_workers = 2  # environment processes
    c.eval.robosuite.noise_reruns = 2  # reruns of an episode that saw noise frames (envs/robosuite_eval.py)
    c.eval.robosuite.python = ""  # interpreter with robosuite; "" = envs.robosuite_setup.robosuite_python()

    if smoke:
        c.dataset.path = ""  # set by the caller
        c.dataset.val_ratio = 0.0
        c.policy.crop_shape = (76, 76)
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
        c.eval.at_end = False
        c.eval.num_episodes = 1
        c.eval.max_steps = 16
        c.eval.video_episodes = 1
        c.eval.robosuite.n_workers = 1
    return c
