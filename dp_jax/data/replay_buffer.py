"""In-memory replay buffer and the Diffusion Policy zarr layout it is stored in.

Layout (zarr format 2, as written by the reference ``ReplayBuffer``)::

    <path>/data/<key>          (n_steps, ...) one row per time step, all episodes concatenated
    <path>/meta/episode_ends   (n_episodes,) int64, cumulative: episode i is rows [ends[i-1], ends[i])
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

_CHUNK_BYTES = 4 << 20  # target chunk size when saving


class DatasetError(ValueError):
    """A dataset on disk is missing, malformed or inconsistent."""


def _check_layout(episode_ends: np.ndarray, shapes: Mapping[str, tuple]) -> None:
    """Raise a one-line ValueError unless episode_ends is 1-D, integer, strictly increasing from > 0, and every
    array (given by its shape) has episode_ends[-1] rows."""
    if episode_ends.ndim != 1 or not np.issubdtype(episode_ends.dtype, np.integer):
        raise ValueError(
            f"episode_ends must be a 1-D integer array, got {episode_ends.dtype} {episode_ends.shape}"
        )
    if len(episode_ends) and (episode_ends[0] <= 0 or np.any(np.diff(episode_ends) <= 0)):
        raise ValueError("episode_ends must be strictly increasing and positive (no empty episodes)")
    n_steps = int(episode_ends[-1]) if len(episode_ends) else 0
    for key, shape in shapes.items():
        if len(shape) == 0 or shape[0] != n_steps:
            n_rows = shape[0] if len(shape) else "no"
            raise ValueError(f"data/{key} has {n_rows} rows but episode_ends[-1] = {n_steps}")


@dataclasses.dataclass(frozen=True)
class ReplayBuffer:
    """Episodes of aligned per-step arrays.

    Attributes:
      data: key -> (n_steps, ...) array, one row per time step, episodes concatenated in order.
      episode_ends: (n_episodes,) int64 cumulative episode ends; the last equals n_steps.
    """

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray

    def __post_init__(self):
        episode_ends = np.asarray(self.episode_ends)
        _check_layout(episode_ends, {key: np.shape(value) for key, value in self.data.items()})
        # Frozen dataclass: normalise the dtype once here so downstream index maths is int64.
        object.__setattr__(self, "episode_ends", episode_ends.astype(np.int64))

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    @property
    def episode_lengths(self) -> np.ndarray:
        """(n_episodes,) int64 steps per episode."""
        return np.diff(self.episode_ends, prepend=0)

    def episode_slice(self, i: int) -> slice:
        """Rows of episode ``i`` (negative counts from the end) as a slice into every data array."""
        if not -self.n_episodes <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range for a buffer of {self.n_episodes} episodes")
        i %= self.n_episodes
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self.episode_ends[i]))


def _is_image(arr) -> bool:
    """(N, H, W, C) with C in {1, 3}: stored as float32 in some datasets, held as uint8 in memory."""
    return len(arr.shape) == 4 and arr.shape[-1] in (1, 3)


def _read_image_uint8(arr) -> np.ndarray:
    """Read an (N, H, W, C) zarr array as uint8, one stored chunk of rows at a time, so a float32 copy of the
    whole array (2.8 GB for Push-T) never exists."""
    if arr.dtype == np.uint8:
        return arr[:]
    out = np.empty(arr.shape, dtype=np.uint8)
    step = arr.chunks[0]
    for start in range(0, arr.shape[0], step):
        block = arr[start : start + step]
        out[start : start + step] = np.clip(np.rint(block), 0, 255)
    return out


def load_zarr_replay_buffer(path: str | os.PathLike, keys: Sequence[str] | None = None) -> ReplayBuffer:
    """Load ``data/<key>`` arrays and ``meta/episode_ends`` from a Diffusion Policy replay-buffer zarr.

    Args:
      path: the ``*.zarr`` directory.
      keys: arrays under ``data/`` to load (default: all). Image arrays (N, H, W, 1|3) come back uint8, rounded
        and clipped to 0..255 if stored as float.

    Raises:
      DatasetError: the path is missing, is not a replay-buffer zarr, lacks a requested key, or its arrays
        disagree with episode_ends.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset not found: {path}")
    import zarr  # here, not at import: robomimic (hdf5) users and robot hosts need no zarr

    try:
        root = zarr.open_group(str(path), mode="r")
    except (FileNotFoundError, zarr.errors.NodeNotFoundError):
        raise DatasetError(f"{path} is not a zarr group") from None
    if "meta/episode_ends" not in root:
        raise DatasetError(f"{path} has no meta/episode_ends: not a replay-buffer zarr")
    available = sorted(root["data"].array_keys()) if "data" in root else []
    keys = available if keys is None else list(keys)
    for key in keys:
        if key not in available:
            raise DatasetError(f"{path}: no array data/{key} (has: {', '.join(available)})")

    episode_ends = root["meta/episode_ends"][:]
    arrays = {key: root[f"data/{key}"] for key in keys}
    # Check row counts from metadata before decoding anything large.
    try:
        _check_layout(episode_ends, {key: arr.shape for key, arr in arrays.items()})
    except ValueError as err:
        raise DatasetError(f"{path}: {err}") from None

    data = {key: _read_image_uint8(arr) if _is_image(arr) else arr[:] for key, arr in arrays.items()}
    return ReplayBuffer(data=data, episode_ends=episode_ends)


def _chunk_rows(arr: np.ndarray) -> int:
    """Rows per chunk so that a chunk is about _CHUNK_BYTES (at least one row, at most the whole array)."""
    row_bytes = max(1, arr[:1].nbytes)
    return int(min(max(1, len(arr)), max(1, _CHUNK_BYTES // row_bytes)))


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary directory beside ``path``; on success it is renamed to ``path`` (replacing an old
    one if ``overwrite``), on error it is removed, so ``path`` never holds a half-written dataset.

    Raises:
      FileExistsError: ``path`` exists and ``overwrite`` is False.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists (pass overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def save_zarr_replay_buffer(path: str | os.PathLike, buffer: ReplayBuffer, overwrite: bool = False) -> None:
    """Write ``buffer`` in the replay-buffer layout (zarr format 2, readable by the reference code).

    The group is written into a temporary directory beside ``path`` and renamed into place, so a crash never
    leaves a half-written dataset at ``path``.

    Raises:
      FileExistsError: ``path`` exists and ``overwrite`` is False.
    """
    import numcodecs
    import zarr

    # Same codec as the reference datasets: zstd with bit shuffle compresses both images and low-dim floats well.
    compressor = numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.BITSHUFFLE)
    with atomic_directory(path, overwrite) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
        for key, value in buffer.data.items():
            value = np.asarray(value)
            arr = root.create_array(
                f"data/{key}",
                shape=value.shape,
                dtype=value.dtype,
                chunks=(_chunk_rows(value),) + value.shape[1:],
                compressors=compressor,
            )
            arr[:] = value
        ends = root.create_array(
            "meta/episode_ends",
            shape=buffer.episode_ends.shape,
            dtype=np.int64,
            chunks=(max(1, buffer.n_episodes),),
            compressors=compressor,
        )
        ends[:] = buffer.episode_ends
