"""Push-T demonstrations (Diffusion Policy's pusht_cchi_v7_replay.zarr) as policy-ready replay buffers."""

from __future__ import annotations

import os

import numpy as np

from dp_jax.data.replay_buffer import ReplayBuffer, load_zarr_replay_buffer

OBS_TYPES = ("keypoint", "image")
# Dataset arrays each observation type is built from.
RAW_KEYS = {"keypoint": ["keypoint", "state", "action"], "image": ["img", "state", "action"]}


def load_pusht(path: str | os.PathLike, obs_type: str) -> ReplayBuffer:
    """Load Push-T episodes with the observation keys the reference PushT datasets build.

    Args:
      path: the replay-buffer zarr.
      obs_type: "keypoint" -> {"obs": (N, 20) float32 = 9 block keypoints (x, y) then agent (x, y), pixels,
        "action": (N, 2) float32 pixels}; "image" -> {"image": (N, 96, 96, 3) uint8, "agent_pos": (N, 2) float32
        pixels, "action": (N, 2)}.
    """
    if obs_type not in OBS_TYPES:
        raise ValueError(f"pusht.load_pusht: unknown obs_type {obs_type!r} (expected one of {OBS_TYPES})")
    # Only the arrays the observation type needs: decoding img for keypoints would cost 2.8 GB for nothing.
    return pusht_from_raw(load_zarr_replay_buffer(path, keys=RAW_KEYS[obs_type]), obs_type)


def pusht_from_raw(raw: ReplayBuffer, obs_type: str) -> ReplayBuffer:
    """The policy's observation keys (see ``load_pusht``) from a buffer holding the dataset's ``RAW_KEYS``:
    "keypoint" (N, 9, 2), "state" (N, >= 2; agent x, y first), "action" (N, 2), "img" (N, 96, 96, 3) uint8."""
    if obs_type == "keypoint":
        n = raw.n_steps
        obs = np.concatenate([raw.data["keypoint"].reshape(n, -1), raw.data["state"][:, :2]], axis=-1)
        data = {"obs": obs.astype(np.float32), "action": raw.data["action"].astype(np.float32)}
    elif obs_type == "image":
        data = {
            "image": raw.data["img"],
            "agent_pos": raw.data["state"][:, :2].astype(np.float32),
            "action": raw.data["action"].astype(np.float32),
        }
    else:
        raise ValueError(f"pusht.pusht_from_raw: unknown obs_type {obs_type!r} (expected one of {OBS_TYPES})")
    return ReplayBuffer(data=data, episode_ends=raw.episode_ends)
