"""One entry point for every dataset format a ReplayBuffer can be read from or written to.

Read: "zarr" (the Diffusion Policy replay-buffer layout), "lerobot" (v2.0, v2.1, v3.0), "rlds" (TFDS, needs the
``rlds`` extra), "robomimic" (hdf5). Write: "zarr", "lerobot" (v2.1, v3.0).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from dp_jax.data.replay_buffer import ReplayBuffer, load_zarr_replay_buffer, save_zarr_replay_buffer

READ_FORMATS = ("zarr", "lerobot", "rlds", "robomimic")
WRITE_FORMATS = ("zarr", "lerobot")


def load_dataset(
    fmt: str,
    path: str | os.PathLike,
    keys: Mapping[str, str] | None = None,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = False,
) -> ReplayBuffer:
    """Read a dataset of format ``fmt`` as a ReplayBuffer.

    Args:
      keys: buffer key -> name in the dataset (a zarr ``data/`` array, a LeRobot feature, a dotted RLDS step
        field, a dotted robomimic demo field). Default: everything, with the format's default names.
      cache_dir: where LeRobot's decoded videos are cached (default: ``lerobot.default_cache_dir()``).
    """
    if fmt == "zarr":
        raw = load_zarr_replay_buffer(path, keys=None if keys is None else list(keys.values()))
        if keys is None:
            return raw
        return ReplayBuffer(data={k: raw.data[n] for k, n in keys.items()}, episode_ends=raw.episode_ends)
    if fmt == "lerobot":
        from dp_jax.data.lerobot import load_lerobot

        return load_lerobot(path, keys, cache_dir=cache_dir, progress=progress)
    if fmt == "rlds":
        from dp_jax.data.rlds import load_rlds

        return load_rlds(path, keys, progress=progress)
    if fmt == "robomimic":
        from dp_jax.data.robomimic import load_robomimic

        return load_robomimic(path, keys, progress=progress)
    raise ValueError(f"dataset format {fmt!r} is not readable (choose from {', '.join(READ_FORMATS)})")


def save_dataset(
    fmt: str,
    path: str | os.PathLike,
    buffer: ReplayBuffer,
    overwrite: bool = False,
    progress: bool = False,
    **lerobot_options,
) -> None:
    """Write ``buffer`` as format ``fmt`` (atomically); ``lerobot_options`` go to ``lerobot.save_lerobot``
    (fps, feature_names, version, task)."""
    if fmt == "zarr":
        save_zarr_replay_buffer(path, buffer, overwrite=overwrite)
    elif fmt == "lerobot":
        from dp_jax.data.lerobot import save_lerobot

        save_lerobot(path, buffer, overwrite=overwrite, progress=progress, **lerobot_options)
    else:
        raise ValueError(f"dataset format {fmt!r} is not writable (choose from {', '.join(WRITE_FORMATS)})")
