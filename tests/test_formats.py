"""Dataset formats: LeRobot (v2.1 and v3.0 layouts built by hand with pyarrow + PyAV, and by our writer),
robomimic hdf5, the converter command, the config hook, and one-line errors."""

import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dp_jax.data import formats, lerobot
from dp_jax.data.lerobot import load_lerobot, save_lerobot
from dp_jax.data.replay_buffer import DatasetError, ReplayBuffer, load_zarr_replay_buffer
from dp_jax.data.robomimic import load_robomimic

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "data" / "pusht"
PUSHT = DATA / "pusht_cchi_v7_replay.zarr"
PUSHT_SMALL = DATA / "pusht_small.zarr"
FPS = 10


def _frames(n: int, h: int = 64, w: int = 64, seed: int = 0) -> np.ndarray:
    """(n, h, w, 3) uint8 smooth moving gradients (what a lossy codec keeps well) plus a little noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    t = np.arange(n)[:, None, None]
    frames = np.stack([(x * 3 + t * 5) % 256, (y * 3 + t * 2) % 256, (x + y + 40 * np.sin(t / 3.0)) % 256], -1)
    return np.clip(frames + rng.integers(-2, 3, frames.shape), 0, 255).astype(np.uint8)


def _write_mp4(path: Path, frames: np.ndarray, codec: str, pix_fmt: str, options: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=Fraction(FPS))
        stream.width, stream.height, stream.pix_fmt, stream.options = (
            frames.shape[2],
            frames.shape[1],
            pix_fmt,
            options,
        )
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


LOSSLESS = ("libx264rgb", "rgb24", {"crf": "0"})
LEROBOT_DEFAULT = ("libsvtav1", "yuv420p", {"crf": "30", "g": "2"})  # LeRobot's recorder default: lossy AV1


def _episode_table(state: np.ndarray, action: np.ndarray, episode: int, start: int, png: list | None = None):
    n = len(action)
    cols = {
        "observation.state": pa.array(list(state), type=pa.list_(pa.float32())),
        "action": pa.array(list(action), type=pa.list_(pa.float32())),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / FPS),
        "frame_index": pa.array(np.arange(n)),
        "episode_index": pa.array(np.full(n, episode)),
        "index": pa.array(np.arange(start, start + n)),
        "task_index": pa.array(np.zeros(n, np.int64)),
    }
    if png is not None:
        cols["observation.images.wrist"] = pa.array([{"bytes": b, "path": None} for b in png])
    return pa.table(cols)


def _png(img: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _features(h, w, with_image=False):
    feats = {
        "observation.image": {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [3], "names": None},
        "action": {"dtype": "float32", "shape": [2], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if with_image:
        feats["observation.images.wrist"] = {"dtype": "image", "shape": [h, w, 3], "names": None}
    return feats


def _episodes_data(lengths, seed=0):
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    return {
        "image": _frames(n, seed=seed),
        "state": rng.normal(size=(n, 3)).astype(np.float32),
        "action": rng.uniform(0, 512, (n, 2)).astype(np.float32),
    }


def make_v21(root: Path, lengths=(12, 9), codec=LOSSLESS, with_image=True) -> dict:
    """A LeRobot v2.1 dataset written with pyarrow and PyAV (one parquet and one mp4 per episode)."""
    data = _episodes_data(lengths)
    ends = np.cumsum(lengths)
    (root / "meta").mkdir(parents=True)
    h, w = data["image"].shape[1:3]
    info = {
        "codebase_version": "v2.1",
        "fps": FPS,
        "chunks_size": 1000,
        "total_episodes": len(lengths),
        "total_frames": int(ends[-1]),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(h, w, with_image),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    lines = [json.dumps({"episode_index": e, "tasks": ["push"], "length": n}) for e, n in enumerate(lengths)]
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    for e, (start, stop) in enumerate(zip(ends - np.array(lengths), ends)):
        s = slice(start, stop)
        png = [_png(img) for img in data["image"][s]] if with_image else None
        file = root / f"data/chunk-000/episode_{e:06d}.parquet"
        file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_episode_table(data["state"][s], data["action"][s], e, start, png), file)
        _write_mp4(root / f"videos/chunk-000/observation.image/episode_{e:06d}.mp4", data["image"][s], *codec)
    return data | {"episode_ends": ends}


def make_v30(root: Path, lengths=(7, 11, 6)) -> dict:
    """A LeRobot v3.0 dataset written with pyarrow and PyAV: episodes 0-1 share data file 0 and video file 0,
    episode 2 is in data file 1 and video chunk 1 (so the reader must follow from_index and from_timestamp)."""
    data = _episodes_data(lengths, seed=1)
    ends = np.cumsum(lengths)
    starts = ends - np.array(lengths)
    h, w = data["image"].shape[1:3]
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": "v3.0",
        "fps": FPS,
        "chunks_size": 1000,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(h, w),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    groups = [((0, 1), 0, 0, 0), ((2,), 0, 1, 1)]  # episodes, data chunk, data file, video chunk
    rows = []
    for episodes, d_chunk, d_file, v_chunk in groups:
        s = slice(starts[episodes[0]], ends[episodes[-1]])
        tables = [
            _episode_table(data["state"][starts[e] : ends[e]], data["action"][starts[e] : ends[e]], e, starts[e])
            for e in episodes
        ]
        file = root / f"data/chunk-{d_chunk:03d}/file-{d_file:03d}.parquet"
        file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables), file)
        video = root / f"videos/observation.image/chunk-{v_chunk:03d}/file-000.mp4"
        _write_mp4(video, data["image"][s], *LOSSLESS)
        for e in episodes:
            rows.append(
                {
                    "episode_index": e,
                    "tasks": ["push"],
                    "length": lengths[e],
                    "data/chunk_index": d_chunk,
                    "data/file_index": d_file,
                    "dataset_from_index": int(starts[e]),
                    "dataset_to_index": int(ends[e]),
                    "videos/observation.image/chunk_index": v_chunk,
                    "videos/observation.image/file_index": 0,
                    "videos/observation.image/from_timestamp": float(starts[e] - s.start) / FPS,
                    "videos/observation.image/to_timestamp": float(ends[e] - s.start) / FPS,
                }
            )
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    return data | {"episode_ends": ends}


KEYS = {"image": "observation.image", "state": "observation.state", "action": "action"}


# ----------------------------------------------------------------------------------------------- LeRobot reading


def test_lerobot_v21_lossless_video_and_png_images_exact(tmp_path):
    expected = make_v21(tmp_path / "ds")
    buf = load_lerobot(tmp_path / "ds", KEYS | {"wrist": "observation.images.wrist"}, use_cache=False)
    np.testing.assert_array_equal(buf.episode_ends, expected["episode_ends"])
    for key in ("image", "state", "action"):
        assert buf.data[key].dtype == expected[key].dtype
        np.testing.assert_array_equal(buf.data[key], expected[key])
    np.testing.assert_array_equal(buf.data["wrist"], expected["image"])  # PNG in the parquet: lossless


def test_lerobot_v21_av1_yuv420_video_within_tolerance(tmp_path):
    """LeRobot records AV1 in yuv420p: chroma is subsampled 2x2 and quantised, so frames come back close, not
    equal. Tolerance: mean absolute error under 3 levels of 255 and 99% of pixels within 20 levels (the gradients'
    wrap-around edges are where 2x2 chroma subsampling errs most; measured 2.6 and 15 at LeRobot's crf 30)."""
    expected = make_v21(tmp_path / "ds", lengths=(10, 8), codec=LEROBOT_DEFAULT, with_image=False)
    buf = load_lerobot(tmp_path / "ds", KEYS, use_cache=False)
    assert buf.data["image"].shape == expected["image"].shape and buf.data["image"].dtype == np.uint8
    err = np.abs(buf.data["image"].astype(int) - expected["image"].astype(int))
    assert err.mean() < 3.0 and np.quantile(err, 0.99) <= 20, (err.mean(), np.quantile(err, 0.99))
    np.testing.assert_array_equal(buf.data["action"], expected["action"])


def test_lerobot_v30_multi_file_layout_exact(tmp_path):
    expected = make_v30(tmp_path / "ds")
    buf = load_lerobot(tmp_path / "ds", KEYS, use_cache=False)
    np.testing.assert_array_equal(buf.episode_ends, expected["episode_ends"])
    for key in KEYS:
        np.testing.assert_array_equal(buf.data[key], expected[key])
    # Default keys: every non-bookkeeping feature, observation. prefix dropped.
    assert sorted(load_lerobot(tmp_path / "ds", use_cache=False).data) == ["action", "image", "state"]


def test_lerobot_decoded_frames_are_cached(tmp_path, monkeypatch):
    make_v30(tmp_path / "ds")
    first = load_lerobot(tmp_path / "ds", KEYS, cache_dir=tmp_path / "cache")
    (cache,) = (tmp_path / "cache").iterdir()
    assert cache.suffix == ".zarr" and not [p for p in (tmp_path / "cache").iterdir() if p.name.startswith(".")]

    def no_decoding(*args):
        raise AssertionError("decoded again despite the cache")

    monkeypatch.setattr(lerobot, "decode_video", no_decoding)
    second = load_lerobot(tmp_path / "ds", KEYS, cache_dir=tmp_path / "cache")
    for key in KEYS:
        np.testing.assert_array_equal(second.data[key], first.data[key])


# ----------------------------------------------------------------------------------------------- LeRobot errors


def _edit_json(path: Path, **changes):
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


def test_lerobot_errors_are_one_line_and_name_file_and_key(tmp_path):
    root = tmp_path / "ds"
    make_v21(root, lengths=(5, 4), with_image=False)
    info = root / "meta" / "info.json"

    def error(keys=KEYS) -> str:
        with pytest.raises(DatasetError) as exc:
            load_lerobot(root, keys, use_cache=False)
        msg = str(exc.value)
        assert "\n" not in msg
        return msg

    msg = error(KEYS | {"depth": "observation.depth"})
    assert str(info) in msg and "'observation.depth'" in msg

    _edit_json(info, codebase_version="v1.6")
    msg = error()
    assert str(info) in msg and "'v1.6'" in msg and "v3.0" in msg
    _edit_json(info, codebase_version="v2.1")

    episodes = root / "meta" / "episodes.jsonl"
    good = episodes.read_text()
    episodes.write_text(good.replace('"length": 4', '"length": 6'))
    msg = error()
    assert "episode_000001" in msg and "6" in msg and "4 rows" in msg
    episodes.write_text(good)

    table = pq.read_table(root / "data/chunk-000/episode_000000.parquet").drop_columns(["action"])
    pq.write_table(table, root / "data/chunk-000/episode_000000.parquet")
    msg = error()
    assert "episode_000000.parquet" in msg and "'action'" in msg


def test_lerobot_video_frame_count_mismatch(tmp_path):
    root = tmp_path / "ds"
    data = make_v21(root, lengths=(5, 4), with_image=False)
    _write_mp4(root / "videos/chunk-000/observation.image/episode_000001.mp4", data["image"][5:8], *LOSSLESS)
    with pytest.raises(DatasetError, match=r"episode_000001\.mp4: episode 1 observation.image frames has 3 rows"):
        load_lerobot(root, KEYS, use_cache=False)
    (root / "meta" / "info.json").unlink()
    with pytest.raises(DatasetError, match=r"info\.json: not found"):
        load_lerobot(root, KEYS, use_cache=False)


def test_lerobot_v30_episode_outside_data_rows(tmp_path):
    root = tmp_path / "ds"
    make_v30(root)
    episodes = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(episodes).to_pylist()
    rows[-1]["dataset_to_index"] += 5
    rows[-1]["length"] += 5
    pq.write_table(pa.Table.from_pylist(rows), episodes)
    with pytest.raises(DatasetError, match=r"episode 2 rows \[18, 29\) outside the 24 data rows"):
        load_lerobot(root, KEYS, use_cache=False)


# ----------------------------------------------------------------------------------------------- LeRobot writing


@pytest.mark.shared_data
@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_pusht_small_zarr_to_lerobot_to_zarr_identical(tmp_path, version):
    original = load_zarr_replay_buffer(PUSHT_SMALL)
    save_lerobot(tmp_path / "lr", original, fps=FPS, version=version)
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert info["codebase_version"] == version and info["features"]["observation.img"]["dtype"] == "video"
    copy = load_lerobot(tmp_path / "lr", use_cache=False)
    formats.save_dataset("zarr", tmp_path / "copy.zarr", copy)
    again = load_zarr_replay_buffer(tmp_path / "copy.zarr")
    np.testing.assert_array_equal(again.episode_ends, original.episode_ends)
    assert sorted(again.data) == sorted(original.data)
    for key, value in original.data.items():
        assert again.data[key].dtype == value.dtype and again.data[key].shape == value.shape, key
        np.testing.assert_array_equal(again.data[key], value, err_msg=key)


def test_writer_multi_episode_and_scalar_columns_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    n = 30
    buf = ReplayBuffer(
        data={
            "image": _frames(n, 32, 48),
            "gray": _frames(n, 16, 16)[..., :1],
            "reward": rng.normal(size=n).astype(np.float64),  # (N,): a scalar column
            "joint": rng.normal(size=(n, 2, 3)).astype(np.float32),
            "action": rng.normal(size=(n, 4)).astype(np.float32),
        },
        episode_ends=np.array([10, 13, 30]),
    )
    for version in ("v2.1", "v3.0"):
        save_lerobot(tmp_path / version, buf, fps=FPS, version=version)
        back = load_lerobot(tmp_path / version, use_cache=False)
        np.testing.assert_array_equal(back.episode_ends, buf.episode_ends)
        for key, value in buf.data.items():
            assert back.data[key].dtype == value.dtype, (version, key)
            np.testing.assert_array_equal(back.data[key], value, err_msg=f"{version} {key}")
    ts = pq.read_table(tmp_path / "v2.1/data/chunk-000/episode_000001.parquet").column("timestamp").to_numpy()
    np.testing.assert_allclose(ts, [0.0, 0.1, 0.2], rtol=1e-6)
    with pytest.raises(FileExistsError):
        save_lerobot(tmp_path / "v3.0", buf)
    with pytest.raises(ValueError, match="v1.6"):
        save_lerobot(tmp_path / "other", buf, version="v1.6")
    assert not (tmp_path / "other").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.shared_data
def test_convert_dataset_command(tmp_path):
    def run(*args):
        cmd = [sys.executable, str(REPO / "tools/convert_dataset.py"), *args]
        return subprocess.run(
            cmd, check=False, capture_output=True, text=True, cwd=tmp_path, env={"DP_JAX_CACHE": str(tmp_path)}
        )

    out = run(
        "--from=zarr", "--to=lerobot", f"--in={PUSHT_SMALL}", f"--out={tmp_path / 'lr'}", "--lerobot_version=v2.1"
    )
    assert out.returncode == 0 and "identical to the input" in out.stdout, out.stderr
    out = run("--from=lerobot", "--to=zarr", f"--in={tmp_path / 'lr'}", f"--out={tmp_path / 'back.zarr'}")
    assert out.returncode == 0, out.stderr
    back, original = load_zarr_replay_buffer(tmp_path / "back.zarr"), load_zarr_replay_buffer(PUSHT_SMALL)
    for key, value in original.data.items():
        np.testing.assert_array_equal(back.data[key], value)
    out = run("--from=lerobot", "--to=zarr", f"--in={tmp_path / 'missing'}", f"--out={tmp_path / 'x.zarr'}")
    assert out.returncode == 2 and out.stderr.strip().splitlines()[-1].startswith("error: dataset not found")


@pytest.mark.shared_data
@pytest.mark.parametrize("variant", ["smoke", "smoke_image"])
def test_training_data_from_lerobot_copy_equals_zarr(tmp_path, variant):
    from configs import pusht as pusht_config
    from dp_jax.datasets import load_training_data

    save_lerobot(tmp_path / "lr", load_zarr_replay_buffer(PUSHT_SMALL), fps=FPS)
    config = pusht_config.get_config(variant)
    config.dataset.path = str(PUSHT_SMALL)
    from_zarr = load_training_data(config)
    config.dataset.format = "lerobot"
    config.dataset.path = str(tmp_path / "lr")
    config.dataset.cache_dir = str(tmp_path / "cache")
    from_lerobot = load_training_data(config)
    assert sorted(from_lerobot.buffer.data) == sorted(from_zarr.buffer.data)
    for key, value in from_zarr.buffer.data.items():
        assert from_lerobot.buffer.data[key].dtype == value.dtype
        np.testing.assert_array_equal(from_lerobot.buffer.data[key], value, err_msg=key)
    np.testing.assert_array_equal(from_lerobot.train_windows, from_zarr.train_windows)
    np.testing.assert_array_equal(from_lerobot.val_windows, from_zarr.val_windows)
    for key, stats in from_zarr.stats.items():
        for name, value in stats.items():
            np.testing.assert_array_equal(from_lerobot.stats[key][name], value)
    config.dataset.key_map.state = "observation.nothing"
    with pytest.raises(DatasetError, match="'observation.nothing'"):
        load_training_data(config)


@pytest.mark.slow
@pytest.mark.shared_data
def test_full_pusht_zarr_to_lerobot_to_zarr_identical(tmp_path):
    original = load_zarr_replay_buffer(PUSHT)
    assert original.n_episodes == 206
    save_lerobot(tmp_path / "lr", original, fps=FPS, version="v3.0")
    formats.save_dataset("zarr", tmp_path / "copy.zarr", load_lerobot(tmp_path / "lr", use_cache=False))
    again = load_zarr_replay_buffer(tmp_path / "copy.zarr")
    np.testing.assert_array_equal(again.episode_ends, original.episode_ends)
    for key, value in original.data.items():
        assert again.data[key].dtype == value.dtype, key
        np.testing.assert_array_equal(again.data[key], value, err_msg=key)


# ----------------------------------------------------------------------------------------------- robomimic


def test_robomimic_hdf5(tmp_path):
    rng = np.random.default_rng(4)
    path = tmp_path / "demos.hdf5"
    demos = {}
    with h5py.File(path, "w") as f:
        for i, n in [(10, 4), (2, 6)]:  # demo_10 after demo_2: numeric order, not text order
            g = f.create_group(f"data/demo_{i}")
            demos[i] = {
                "img": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
                "eef": rng.normal(size=(n, 3)),
                "act": rng.normal(size=(n, 7)).astype(np.float32),
            }
            g["obs/agentview_image"], g["obs/eef_pos"], g["actions"] = (
                demos[i]["img"],
                demos[i]["eef"],
                demos[i]["act"],
            )
            g["rewards"] = np.zeros(n)
    buf = load_robomimic(path)
    assert sorted(buf.data) == ["action", "agentview_image", "eef_pos"]
    np.testing.assert_array_equal(buf.episode_ends, [6, 10])
    np.testing.assert_array_equal(buf.data["action"], np.concatenate([demos[2]["act"], demos[10]["act"]]))
    np.testing.assert_array_equal(buf.data["agentview_image"], np.concatenate([demos[2]["img"], demos[10]["img"]]))
    with h5py.File(path, "a") as f:
        del f["data/demo_10/obs/eef_pos"]
        f["data/demo_10/obs/eef_pos"] = np.zeros((3, 3))
    with pytest.raises(
        DatasetError, match=r"demos\.hdf5:data/demo_10: obs/eef_pos has 3 rows but the episode has length 4"
    ):
        load_robomimic(path)
    with pytest.raises(DatasetError, match=r"no feature 'obs.wrist'"):
        load_robomimic(path, {"wrist": "obs.wrist"})
