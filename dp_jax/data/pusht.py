"""Push-T demonstrations (Diffusion Policy's pusht_cchi_v7_replay.zarr) as policy-ready replay buffers."""

from __future__ import annotations

import os

import numpy as np

from dp_jax.data.replay_buffer import ReplayBuffer, load_zarr_replay_buffer

OBS_TYPES = ("keypoint", "image")


def load_pusht(path: str | os.PathLike, obs_type: str) -> ReplayBuffer:
    """Load Push-T episodes with the observation keys the reference PushT datasets build.

    Args:
      path: the replay-buffer zarr.
      obs_type: "keypoint" -> {"obs": (N, 20) float32 = 9 block keypoints (x, y) then agent (x, y), pixels,
        "action": (N, 2) float32 pixels}; "image" -> {"image": (N, 96, 96, 3) uint8, "agent_pos": (N, 2) float32
        pixels, "action": (N, 2)}.
    """
    if obs_type == "keypoint":
        # Only the low-dim arrays: decoding img would cost 2.8 GB for nothing.
        raw = load_zarr_replay_buffer(path, keys=["keypoint", "state", "action"])
        n = raw.n_steps
        obs = np.concatenate([raw.data["keypoint"].reshape(n, -1), raw.data["state"][:, :2]], axis=-1)
        data = {"obs": obs.astype(np.float32), "action": raw.data["action"].astype(np.float32)}
    elif obs_type == "image":
        raw = load_zarr_replay_buffer(path, keys=["img", "state", "action"])
        data = {
            "image": raw.data["img"],
            "agent_pos": raw.data["state"][:, :2].astype(np.float32),
            "action": raw.data["action"].astype(np.float32),
        }
    else:
        raise ValueError(f"pusht.load_pusht: unknown obs_type {obs_type!r} (expected one of {OBS_TYPES})")
    return ReplayBuffer(data=data, episode_ends=raw.episode_ends)
