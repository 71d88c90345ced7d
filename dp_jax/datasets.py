"""From a config to training data on the device: replay buffer, episode split, windows, normalizer statistics."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import ml_collections
import numpy as np

from dp_jax import normalizer
from dp_jax.data import sequence
from dp_jax.data.replay_buffer import DatasetError, ReplayBuffer
from dp_jax.training import DeviceData

ROBOMIMIC_TASKS = ("lift", "can", "square")
PUSHT_DATA_HINT = (
    "get the Push-T demonstrations from the Diffusion Policy site "
    "(https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip), unzip them and pass "
    "--config.dataset.path=<dir>/pusht_cchi_v7_replay.zarr"
)


@dataclasses.dataclass(frozen=True)
class TrainingData:
    buffer: ReplayBuffer
    train_windows: np.ndarray  # (N_train, Tp) int32 buffer indices
    val_windows: np.ndarray  # (N_val, Tp) int32
    stats: dict  # {key: {"scale", "offset", ...}} for "action" and each low-dim observation key
    obs_keys: tuple[str, ...]
    n_obs_steps: int
    n_train_episodes: int

    @property
    def action_dim(self) -> int:
        return self.buffer.data["action"].shape[-1]

    @property
    def n_train_windows(self) -> int:
        return self.train_windows.shape[0]

    @property
    def device_data(self) -> DeviceData:
        arrays = {k: self.buffer.data[k] for k in self.obs_keys + ("action",)}
        return DeviceData(arrays=arrays, windows=self.train_windows)

    @property
    def example_obs(self) -> dict:
        """Raw observations of the first window, (1, To, ...)."""
        rows = self.train_windows[:1, : self.n_obs_steps]
        return {k: self.buffer.data[k][rows] for k in self.obs_keys}

    def meta_json(self) -> dict:
        """What a checkpoint needs besides arrays: statistics and the observation/action spec."""
        return {
            "stats": normalizer.stats_to_json(self.stats),
            "obs_shapes": {k: list(self.buffer.data[k].shape[1:]) for k in self.obs_keys},
            "obs_dtypes": {k: str(self.buffer.data[k].dtype) for k in self.obs_keys},
            "action_dim": self.action_dim,
        }


def load_replay_buffer(config: ml_collections.ConfigDict) -> ReplayBuffer:
    path = Path(config.dataset.path)
    fmt = config.dataset.get("format", "zarr")
    if config.task == "pusht":
        from dp_jax.data import pusht

        if not path.exists():
            raise DatasetError(f"dataset not found: {path}; {PUSHT_DATA_HINT}")
        if fmt == "zarr":
            return pusht.load_pusht(path, config.obs_type)
        return pusht.pusht_from_raw(_load_raw(config, pusht.RAW_KEYS[config.obs_type]), config.obs_type)
    if config.task in ROBOMIMIC_TASKS:
        return _load_robomimic_task(config)
    if fmt != "zarr":
        raise ValueError(f"config.dataset.format={fmt!r}: task {config.task!r} reads only its own zarr demos")
    if config.task == "lift_mjx":
        from envs.lift_mjx import task as lift_task  # makes its own demonstrations on first use

        d = config.dataset
        return lift_task.load_lift(lift_task.ensure_demos(path, d.n_demos, d.seed), d.n_demos)
    raise ValueError(f"config.task: unknown task {config.task!r}")


def _load_robomimic_task(config: ml_collections.ConfigDict) -> ReplayBuffer:
    """The policy's observation keys (``obs/<key>`` of each demo) and ``config.dataset.action_key`` as
    ``action``; absolute actions converted to pos + rot6d + gripper; low-dim observations as float32."""
    from dp_jax import robomimic_config
    from dp_jax.data import robomimic

    d = config.dataset
    path = Path(d.path)
    if not path.is_file():
        hint = robomimic_config.data_hint(config.task)
        raise DatasetError(f"dataset not found: {d.path or '(config.dataset.path is empty)'}; {hint}")
    obs_keys = tuple(config.policy.image_keys) + tuple(config.policy.lowdim_keys)
    keys = {k: f"obs.{k}" for k in obs_keys} | {"action": d.action_key}
    raw = robomimic.load_robomimic(path, keys, filter_key=d.filter_key or None)
    data = {k: v if v.dtype == np.uint8 else v.astype(np.float32) for k, v in raw.data.items()}
    if d.abs_action:
        try:
            data["action"] = robomimic.abs_actions_to_rot6d(data["action"])
        except ValueError as e:
            raise DatasetError(f"{path}: {d.action_key}: {e}") from None
    return ReplayBuffer(data=data, episode_ends=raw.episode_ends)


def _load_raw(config: ml_collections.ConfigDict, raw_keys: list[str]) -> ReplayBuffer:
    """The task's raw arrays from a dataset of config.dataset.format (lerobot | rlds | robomimic), renamed by
    config.dataset.key_map (raw key -> the dataset's feature name)."""
    from dp_jax.data import formats

    d = config.dataset
    mapping = dict(d.get("key_map", {}))
    missing = [k for k in raw_keys if k not in mapping]
    if missing:
        raise ValueError(f"config.dataset.key_map: no feature name for {', '.join(missing)} (format {d.format})")
    return formats.load_dataset(
        d.format, d.path, {k: mapping[k] for k in raw_keys}, cache_dir=d.get("cache_dir") or None
    )


def check_config(config: ml_collections.ConfigDict) -> None:
    t = config.train
    for name in ("log_every", "checkpoint_every", "num_steps"):
        if t[name] % t.steps_per_call:
            raise ValueError(
                f"config.train.{name}={t[name]} must be a multiple of "
                f"config.train.steps_per_call={t.steps_per_call}"
            )
    if config.eval.every_steps % t.steps_per_call:
        raise ValueError(
            f"config.eval.every_steps={config.eval.every_steps} must be a multiple of "
            f"config.train.steps_per_call={t.steps_per_call}"
        )
    if config.n_obs_steps + config.n_action_steps - 1 > config.horizon:
        raise ValueError(
            f"config: n_obs_steps + n_action_steps - 1 = "
            f"{config.n_obs_steps + config.n_action_steps - 1} exceeds horizon={config.horizon}"
        )


def load_training_data(config: ml_collections.ConfigDict) -> TrainingData:
    check_config(config)
    buffer = load_replay_buffer(config)
    d = config.dataset
    train_mask, val_mask = sequence.episode_split(
        buffer.n_episodes, d.val_ratio, d.max_train_episodes or None, d.split_seed
    )
    windows = dict(horizon=config.horizon, pad_before=config.n_obs_steps - 1, pad_after=config.n_action_steps - 1)
    train_windows = sequence.window_index_table(buffer.episode_ends, episode_mask=train_mask, **windows)
    val_windows = sequence.window_index_table(buffer.episode_ends, episode_mask=val_mask, **windows)
    if train_windows.shape[0] == 0:
        raise DatasetError(f"{d.path}: no training windows of horizon {config.horizon}")
    lowdim_keys = tuple(config.policy.lowdim_keys)
    # Statistics over the whole buffer, as the reference does; config.dataset.identity_dims (key -> dims) lists
    # dims left as they are (robomimic's absolute rotations and gripper).
    identity = d.get("identity_dims") or {}
    stats = {
        k: normalizer.fit_limits(buffer.data[k].reshape(buffer.n_steps, -1), identity_dims=identity.get(k))
        for k in lowdim_keys + ("action",)
    }
    return TrainingData(
        buffer=buffer,
        train_windows=train_windows,
        val_windows=val_windows,
        stats=stats,
        obs_keys=tuple(config.policy.image_keys) + lowdim_keys,
        n_obs_steps=config.n_obs_steps,
        n_train_episodes=int(train_mask.sum()),
    )
