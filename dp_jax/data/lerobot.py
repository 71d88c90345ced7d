"""LeRobot datasets as replay buffers: a reader for codebase versions v2.0, v2.1 and v3.0, a writer for v2.1 and v3.0.

Layouts (from the LeRobot dataset documentation)::

    v2.x  meta/info.json        codebase_version, fps, chunks_size, data_path, video_path, features
          meta/episodes.jsonl   one {"episode_index", "tasks", "length"} per line
          meta/tasks.jsonl      one {"task_index", "task"} per line
          data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet              one file per episode
          videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4    one per episode and camera
    v3.0  meta/info.json        as above, with data_path / video_path over chunk_index and file_index
          meta/episodes/chunk-XXX/file-XXX.parquet   per episode: episode_index, length, data/chunk_index,
                                data/file_index, dataset_from_index, dataset_to_index, and per camera
                                videos/<key>/chunk_index, videos/<key>/file_index, videos/<key>/from_timestamp
          meta/tasks.parquet, meta/stats.json
          data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet              many episodes per file
          videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4    episodes back to back

Features of dtype "video" are decoded once to uint8 (H, W, C) frames with PyAV and the decoded buffer is cached as a
replay-buffer zarr (written atomically), keyed by the dataset's files, so later loads read the cache. Features of
dtype "image" (PNG/JPEG bytes in the parquet) are decoded with Pillow.

The writer stores images as lossless H.264 (libx264rgb, crf 0, rgb24), so a zarr -> LeRobot -> zarr round trip is
exact; LeRobot's own recorder defaults to lossy AV1 (yuv420p).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path

import numpy as np

from dp_jax.data.formats_common import check_episode_rows, is_image, select_keys
from dp_jax.data.replay_buffer import (
    DatasetError,
    ReplayBuffer,
    atomic_directory,
    load_zarr_replay_buffer,
    save_zarr_replay_buffer,
)

READ_VERSIONS = ("v2.0", "v2.1", "v3.0")
WRITE_VERSIONS = ("v2.1", "v3.0")
# Per-frame bookkeeping columns every LeRobot dataset has; not read into the buffer unless asked for.
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CHUNKS_SIZE = 1000  # files per chunk directory, LeRobot's default


def _tqdm(iterable, progress: bool, **kwargs):
    if not progress:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, **kwargs)


# ----------------------------------------------------------------------------------------------- reading


def read_info(root: Path) -> dict:
    """meta/info.json, checked for a supported codebase_version and the keys the reader needs."""
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DatasetError(f"{info_path}: not found; {root} is not a LeRobot dataset")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{info_path}: invalid JSON ({err})") from None
    version = info.get("codebase_version")
    if version not in READ_VERSIONS:
        raise DatasetError(
            f"{info_path}: codebase_version {version!r} is not supported (supported: {', '.join(READ_VERSIONS)})"
        )
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DatasetError(f"{info_path}: no key {key!r}")
    return info


def _episodes_v2(root: Path) -> list[dict]:
    path = root / "meta" / "episodes.jsonl"
    if not path.is_file():
        raise DatasetError(f"{path}: not found")
    episodes = []
    for line_no, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            episodes.append({"episode_index": int(row["episode_index"]), "length": int(row["length"])})
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise DatasetError(f"{path}:{line_no}: bad episode record ({err!r})") from None
    return sorted(episodes, key=lambda e: e["episode_index"])


def _episodes_v3(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet episode files")
    episodes = []
    for file in files:
        table = pq.read_table(file)
        for key in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
            if key not in table.column_names:
                raise DatasetError(f"{file}: no column {key!r}")
        episodes.extend(table.to_pylist())
    return sorted(episodes, key=lambda e: e["episode_index"])


def _is_numeric(dtype: str) -> bool:
    try:
        return np.dtype(dtype).kind in "biuf"
    except TypeError:
        return False


def _column_to_array(column, feature: dict, where: str, name: str) -> np.ndarray:
    """A parquet column (scalars, or nested lists of total size prod(shape) per row) -> (n_rows, ...) array of the
    feature's dtype; scalar columns give (n_rows,), list columns (n_rows, *shape)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n_rows = len(column)
    values = column
    while (
        pa.types.is_list(values.type)
        or pa.types.is_fixed_size_list(values.type)
        or pa.types.is_large_list(values.type)
    ):
        values = pc.list_flatten(values)
    try:
        flat = values.to_numpy(zero_copy_only=False).astype(np.dtype(feature["dtype"]), copy=False)
    except TypeError as err:
        raise DatasetError(
            f"{where}: feature {name!r} of dtype {feature['dtype']!r} is not numeric ({err})"
        ) from None
    if values is column:
        return flat
    shape = tuple(int(s) for s in feature["shape"])
    if flat.size != n_rows * math.prod(shape):
        raise DatasetError(f"{where}: {name} has {flat.size} values for {n_rows} rows of shape {list(shape)}")
    return flat.reshape((n_rows,) + shape)


def _decode_images(column, where: str, name: str) -> np.ndarray:
    """A column of {"bytes", "path"} structs (LeRobot "image" features: PNG/JPEG) -> (n_rows, H, W, C) uint8."""
    from PIL import Image

    frames = []
    for row in column.to_pylist():
        data = row.get("bytes") if isinstance(row, dict) else None
        if not data:
            raise DatasetError(f"{where}: {name} has a row without image bytes")
        img = np.asarray(Image.open(io.BytesIO(data)))
        frames.append(img[..., None] if img.ndim == 2 else img)
    return np.stack(frames).astype(np.uint8, copy=False)


def decode_video(path: Path, n_channels: int = 3) -> np.ndarray:
    """Every frame of an mp4, in presentation order, as (T, H, W, n_channels) uint8 RGB (or the first channel)."""
    import av

    if not path.is_file():
        raise DatasetError(f"{path}: video file not found")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    except av.error.FFmpegError as err:
        raise DatasetError(f"{path}: cannot decode video ({err})") from None
    if not frames:
        raise DatasetError(f"{path}: video has no frames")
    return np.stack(frames)[..., :n_channels]


def _file_fingerprint(root: Path, keys: Mapping[str, str]) -> str:
    """Hash of the dataset's metadata, file sizes and modification times and the key mapping (the cache key)."""
    h = hashlib.sha256()
    h.update(json.dumps({"root": str(root.resolve()), "keys": sorted(keys.items())}).encode())
    for sub in ("meta", "data", "videos"):
        for file in sorted((root / sub).rglob("*")):
            if file.is_file():
                st = file.stat()
                h.update(f"{file.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def default_cache_dir() -> Path:
    """$DP_JAX_CACHE, else $XDG_CACHE_HOME/dp_jax, else ~/.cache/dp_jax (then /lerobot)."""
    base = (
        os.environ.get("DP_JAX_CACHE") or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dp_jax"
    )
    return Path(base) / "lerobot"


def load_lerobot(
    path: str | os.PathLike,
    keys: Mapping[str, str] | None = None,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    progress: bool = False,
) -> ReplayBuffer:
    """Load a local LeRobot dataset (v2.0, v2.1 or v3.0) as a ReplayBuffer.

    Args:
      path: the dataset root (holding meta/info.json).
      keys: buffer key -> LeRobot feature name, e.g. {"img": "observation.image", "action": "action"}. Default:
        every feature but the bookkeeping columns, named by ``formats_common.default_keys``
        (``observation.state`` -> ``state``).
      cache_dir: where decoded videos are cached (default ``default_cache_dir()``).
      use_cache: read and write the decoded-frame cache (only used when a video feature is requested).
      progress: show a tqdm bar over episodes.

    Returns:
      Episodes in episode_index order. Numeric features keep their info.json dtype, (N,) for scalar columns and
      (N, *shape) for list columns; video and image features are (N, H, W, C) uint8.

    Raises:
      DatasetError (one line, naming the file and key): no meta/info.json, an unsupported codebase_version, a
        missing feature, a missing or undecodable file, or an episode whose rows / frames disagree with its length.
    """
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"dataset not found: {root}")
    info = read_info(root)
    info_path = root / "meta" / "info.json"
    features = info["features"]
    readable = [n for n, f in features.items() if f["dtype"] in ("video", "image") or _is_numeric(f["dtype"])]
    keys = select_keys(
        keys, [n for n in readable if n not in BOOKKEEPING] if keys is None else features, info_path
    )
    visual = {k: n for k, n in keys.items() if features[n]["dtype"] == "video"}
    cache = None
    if visual and use_cache:
        cache = Path(cache_dir or default_cache_dir()) / f"{root.name}-{_file_fingerprint(root, keys)}.zarr"
        if cache.exists():
            return load_zarr_replay_buffer(cache)
    v3 = info["codebase_version"] == "v3.0"
    episodes = _episodes_v3(root) if v3 else _episodes_v2(root)
    if not episodes:
        raise DatasetError(f"{root}: no episodes")
    columns = [n for n in keys.values() if features[n]["dtype"] != "video"]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    tables = _Tables(root, info, columns)
    videos = _Videos(root, info)
    for ep in _tqdm(episodes, progress, desc=f"reading {root.name}", unit="episode"):
        length = int(ep["length"])
        table, where = tables.episode(ep, v3)
        for key, name in keys.items():
            feature = features[name]
            if feature["dtype"] == "video":
                arr = videos.episode(ep, name, feature, v3, where=info_path)
                check_episode_rows(
                    f"{videos.last_path}", f"episode {ep['episode_index']} {name} frames", len(arr), length
                )
            else:
                col = table.column(name)
                arr = (
                    _decode_images(col, where, name)
                    if feature["dtype"] == "image"
                    else _column_to_array(col, feature, where, name)
                )
                check_episode_rows(where, f"episode {ep['episode_index']} {name}", len(arr), length)
            parts[key].append(arr)
    data = {key: np.concatenate(chunks) for key, chunks in parts.items()}
    buffer = ReplayBuffer(data=data, episode_ends=np.cumsum([int(e["length"]) for e in episodes]))
    if cache is not None:
        save_zarr_replay_buffer(cache, buffer, overwrite=True)
    return buffer


class _Tables:
    """Per-episode parquet rows: v2 reads one file per episode, v3 slices the concatenated data files."""

    def __init__(self, root: Path, info: dict, columns: list[str]):
        self.root, self.info, self.columns = root, info, columns
        self._v3_table = None
        self._v3_where = ""

    def _read(self, file: Path):
        import pyarrow.parquet as pq

        if not file.is_file():
            raise DatasetError(f"{file}: data file not found")
        schema = pq.read_schema(file)
        for name in self.columns:
            if name not in schema.names:
                raise DatasetError(f"{file}: no column {name!r} (info.json lists it as a feature)")
        return pq.read_table(file, columns=self.columns)

    def episode(self, ep: dict, v3: bool):
        if not v3:
            index = int(ep["episode_index"])
            rel = self.info["data_path"].format(
                episode_chunk=index // self.info.get("chunks_size", CHUNKS_SIZE), episode_index=index
            )
            file = self.root / rel
            return self._read(file), str(file)
        if self._v3_table is None:
            import pyarrow as pa

            files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
            if not files:
                raise DatasetError(f"{self.root / 'data'}: no chunk-*/file-*.parquet data files")
            self._v3_table = pa.concat_tables([self._read(f) for f in files])
            self._v3_where = f"{self.root / 'data'} ({len(files)} files)"
        start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        if stop > self._v3_table.num_rows or start < 0 or stop < start:
            raise DatasetError(
                f"{self._v3_where}: episode {ep['episode_index']} rows [{start}, {stop}) outside the "
                f"{self._v3_table.num_rows} data rows"
            )
        return self._v3_table.slice(start, stop - start), self._v3_where


class _Videos:
    """Per-episode frames; each camera's last decoded file is kept, since v3 episodes share files in order."""

    def __init__(self, root: Path, info: dict):
        self.root, self.info = root, info
        self.last_path: Path | None = None
        self._decoded: dict[str, tuple[Path, np.ndarray]] = {}  # camera -> its last decoded file and frames

    def _decode(self, name: str, path: Path, n_channels: int) -> np.ndarray:
        if name not in self._decoded or self._decoded[name][0] != path:
            self._decoded[name] = (path, decode_video(path, n_channels))
        self.last_path = path
        return self._decoded[name][1]

    def episode(self, ep: dict, name: str, feature: dict, v3: bool, where: Path) -> np.ndarray:
        template = self.info.get("video_path")
        if not template:
            raise DatasetError(f"{where}: feature {name!r} is a video but info.json has no video_path")
        n_channels = 1 if int(feature["shape"][-1]) == 1 else 3
        index = int(ep["episode_index"])
        if not v3:
            chunk = index // self.info.get("chunks_size", CHUNKS_SIZE)
            path = self.root / template.format(episode_chunk=chunk, video_key=name, episode_index=index)
            return self._decode(name, path, n_channels)
        try:
            chunk, file = int(ep[f"videos/{name}/chunk_index"]), int(ep[f"videos/{name}/file_index"])
            start = round(float(ep[f"videos/{name}/from_timestamp"]) * float(self.info["fps"]))
        except KeyError as err:
            raise DatasetError(f"{self.root / 'meta' / 'episodes'}: no column {err.args[0]!r}") from None
        path = self.root / template.format(video_key=name, chunk_index=chunk, file_index=file)
        frames = self._decode(name, path, n_channels)
        return frames[start : start + int(ep["length"])]


# ----------------------------------------------------------------------------------------------- writing


def _nested_list_array(arr: np.ndarray):
    """(N, d1, ..., dk) -> pyarrow column of N fixed-size nested lists; (N,) -> a scalar column."""
    import pyarrow as pa

    values = pa.array(arr.reshape(-1))
    for size in reversed(arr.shape[1:]):
        values = pa.FixedSizeListArray.from_arrays(values, int(size))
    return values


def _stats(arr: np.ndarray) -> dict:
    """LeRobot-style statistics: per-dimension min/max/mean/std/count; images per channel in [0, 1], (C, 1, 1)."""
    if is_image(arr):
        x = arr.astype(np.float64) / 255.0
        reduce = lambda f: f(x, axis=(0, 1, 2)).reshape(-1, 1, 1).tolist()
    else:
        x = arr.astype(np.float64)
        reduce = lambda f: f(x, axis=0).tolist()
    return {
        "min": reduce(np.min),
        "max": reduce(np.max),
        "mean": reduce(np.mean),
        "std": reduce(np.std),
        "count": [len(arr)],
    }


def _feature_spec(arr: np.ndarray, fps: float) -> dict:
    if is_image(arr):
        h, w, c = arr.shape[1:]
        return {
            "dtype": "video",
            "shape": [h, w, c],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "h264",
                "video.pix_fmt": "rgb24",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": c,
                "has_audio": False,
            },
        }
    return {"dtype": str(arr.dtype), "shape": list(arr.shape[1:]) or [1], "names": None}


def encode_video(path: Path, frames: np.ndarray, fps: float) -> None:
    """Write (T, H, W, 1|3) uint8 frames as lossless H.264 (libx264rgb, crf 0, rgb24) in an mp4 at ``fps``."""
    import av

    if frames.shape[-1] == 1:
        frames = np.repeat(frames, 3, axis=-1)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264rgb", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "rgb24"
        stream.options = {"crf": "0", "preset": "veryfast"}
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def save_lerobot(
    path: str | os.PathLike,
    buffer: ReplayBuffer,
    fps: float = 10.0,
    feature_names: Mapping[str, str] | None = None,
    version: str = "v3.0",
    task: str = "",
    overwrite: bool = False,
    progress: bool = False,
) -> None:
    """Write ``buffer`` as a LeRobot dataset of codebase ``version`` "v2.1" or "v3.0".

    (N, H, W, 1|3) uint8 arrays become lossless H.264 videos; other arrays parquet columns of their dtype ((N,)
    arrays scalar columns, (N, ...) arrays fixed-size lists). Every frame gets LeRobot's bookkeeping columns
    (timestamp = frame_index / fps seconds, frame_index, episode_index, index, task_index 0 for the one ``task``).
    v3.0 puts all episodes in one data file and one video file per camera. Statistics go to
    meta/episodes_stats.jsonl (v2.1) or meta/stats.json (v3.0). The dataset is written to a temporary directory
    beside ``path`` and renamed into place.

    Args:
      feature_names: buffer key -> LeRobot feature name (default ``formats_common.default_feature_names``).

    Raises:
      ValueError: unknown version or a feature name clashing with a bookkeeping column.
      FileExistsError: ``path`` exists and ``overwrite`` is False.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dp_jax.data.formats_common import default_feature_names

    if version not in WRITE_VERSIONS:
        raise ValueError(
            f"LeRobot version {version!r} cannot be written (choose from {', '.join(WRITE_VERSIONS)})"
        )
    names = dict(feature_names) if feature_names is not None else default_feature_names(buffer.data)
    for key, name in names.items():
        if name in BOOKKEEPING or key not in buffer.data:
            raise ValueError(
                f"feature {name!r} for buffer key {key!r}: not a buffer key or a reserved column name"
            )
    arrays = {names[k]: np.asarray(buffer.data[k]) for k in names}
    features = {name: _feature_spec(arr, fps) for name, arr in arrays.items()}
    for col, dtype in zip(BOOKKEEPING, ("float32", "int64", "int64", "int64", "int64")):
        features[col] = {"dtype": dtype, "shape": [1], "names": None}
    video_names = [n for n, f in features.items() if f["dtype"] == "video"]
    n_ep, n_steps = buffer.n_episodes, buffer.n_steps
    v3 = version == "v3.0"
    info = {
        "codebase_version": version,
        "robot_type": None,
        "total_episodes": n_ep,
        "total_frames": n_steps,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{n_ep}"},
        "features": features,
    }
    if v3:
        info |= {
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
            if video_names
            else None,
        }
    else:
        info |= {
            "total_videos": n_ep * len(video_names),
            "total_chunks": math.ceil(n_ep / CHUNKS_SIZE),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
            if video_names
            else None,
        }

    def frame_table(rows: slice, episode_ids: np.ndarray) -> pa.Table:
        frame_index = np.arange(rows.start, rows.stop) - episode_starts[episode_ids]
        cols = {
            n: _nested_list_array(arr[rows]) if arr.ndim > 1 else pa.array(arr[rows])
            for n, arr in arrays.items()
            if features[n]["dtype"] != "video"
        }
        cols["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
        cols["frame_index"] = pa.array(frame_index.astype(np.int64))
        cols["episode_index"] = pa.array(episode_ids.astype(np.int64))
        cols["index"] = pa.array(np.arange(rows.start, rows.stop, dtype=np.int64))
        cols["task_index"] = pa.array(np.zeros(rows.stop - rows.start, np.int64))
        return pa.table(cols)

    episode_of_row = np.repeat(np.arange(n_ep), buffer.episode_lengths)
    episode_starts = buffer.episode_ends - buffer.episode_lengths
    with atomic_directory(path, overwrite) as tmp:
        meta = tmp / "meta"
        meta.mkdir()
        if v3:
            (tmp / "data" / "chunk-000").mkdir(parents=True)
            pq.write_table(frame_table(slice(0, n_steps), episode_of_row), tmp / "data/chunk-000/file-000.parquet")
            for name in _tqdm(video_names, progress, desc="encoding videos", unit="camera"):
                encode_video(
                    tmp / info["video_path"].format(video_key=name, chunk_index=0, file_index=0), arrays[name], fps
                )
            rows = []
            for e in range(n_ep):
                s = buffer.episode_slice(e)
                row = {
                    "episode_index": e,
                    "tasks": [task],
                    "length": s.stop - s.start,
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": s.start,
                    "dataset_to_index": s.stop,
                }
                for name in video_names:
                    row |= {
                        f"videos/{name}/chunk_index": 0,
                        f"videos/{name}/file_index": 0,
                        f"videos/{name}/from_timestamp": s.start / fps,
                        f"videos/{name}/to_timestamp": s.stop / fps,
                    }
                row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
                rows.append(row)
            (meta / "episodes" / "chunk-000").mkdir(parents=True)
            pq.write_table(pa.Table.from_pylist(rows), meta / "episodes/chunk-000/file-000.parquet")
            pq.write_table(pa.table({"task_index": [0], "task": [task]}), meta / "tasks.parquet")
            (meta / "stats.json").write_text(json.dumps({n: _stats(a) for n, a in arrays.items()}))
        else:
            episodes, stats = [], []
            for e in _tqdm(range(n_ep), progress, desc="writing episodes", unit="episode"):
                s = buffer.episode_slice(e)
                chunk = e // CHUNKS_SIZE
                file = tmp / info["data_path"].format(episode_chunk=chunk, episode_index=e)
                file.parent.mkdir(parents=True, exist_ok=True)
                pq.write_table(frame_table(s, episode_of_row[s]), file)
                for name in video_names:
                    video = info["video_path"].format(episode_chunk=chunk, video_key=name, episode_index=e)
                    encode_video(tmp / video, arrays[name][s], fps)
                episodes.append({"episode_index": e, "tasks": [task], "length": s.stop - s.start})
                stats.append({"episode_index": e, "stats": {n: _stats(a[s]) for n, a in arrays.items()}})
            (meta / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in episodes))
            (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stats))
            (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
        (meta / "info.json").write_text(json.dumps(info, indent=2))
