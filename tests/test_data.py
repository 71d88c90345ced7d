"""dp_jax.data: replay buffer (zarr load/save, errors), episode split, window index table, Push-T loader."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from dp_jax.data import replay_buffer as rb
from dp_jax.data.pusht import load_pusht
from dp_jax.data.replay_buffer import DatasetError, ReplayBuffer, load_zarr_replay_buffer, save_zarr_replay_buffer
from dp_jax.data.sequence import episode_split, window_index_table

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
PUSHT = DATA / "pusht" / "pusht_cchi_v7_replay.zarr"
PUSHT_SMALL = DATA / "pusht" / "pusht_small.zarr"
needs_pusht = pytest.mark.shared_data  # reads ../shared/data beside the checkout (CI has it)
needs_pusht_small = pytest.mark.shared_data


def _md5_12(arr: np.ndarray) -> str:
    return hashlib.md5(arr.tobytes()).hexdigest()[:12]


def _write_zarr(path, arrays: dict, chunk_rows=None):
    """Write {"data/x": array, "meta/episode_ends": array, ...} as a zarr v2 group (test fixture)."""
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for name, value in arrays.items():
        chunks = (chunk_rows or max(1, len(value)),) + value.shape[1:]
        root.create_array(name, shape=value.shape, dtype=value.dtype, chunks=chunks)[:] = value


# ----------------------------------------------------------------------------------------------- ReplayBuffer


def test_replay_buffer_properties_and_validation():
    buf = ReplayBuffer(data={"x": np.arange(10.0)[:, None]}, episode_ends=np.array([3, 7, 10], np.int32))
    assert buf.episode_ends.dtype == np.int64
    assert (buf.n_episodes, buf.n_steps) == (3, 10)
    np.testing.assert_array_equal(buf.episode_lengths, [3, 4, 3])
    assert buf.episode_slice(0) == slice(0, 3)
    assert buf.episode_slice(1) == slice(3, 7)
    assert buf.episode_slice(-1) == slice(7, 10)
    with pytest.raises(IndexError):
        buf.episode_slice(3)

    with pytest.raises(ValueError, match=r"^data/y has 9 rows but episode_ends\[-1\] = 10$"):
        ReplayBuffer(data={"x": np.zeros((10, 2)), "y": np.zeros((9, 2))}, episode_ends=np.array([4, 10]))
    with pytest.raises(ValueError, match="strictly increasing"):
        ReplayBuffer(data={"x": np.zeros((10, 2))}, episode_ends=np.array([4, 4, 10]))
    with pytest.raises(ValueError, match="strictly increasing"):
        ReplayBuffer(data={"x": np.zeros((10, 2))}, episode_ends=np.array([0, 10]))
    with pytest.raises(ValueError, match="integer"):
        ReplayBuffer(data={"x": np.zeros((10, 2))}, episode_ends=np.array([4.0, 10.0]))


# ----------------------------------------------------------------------------------------------- zarr I/O


@needs_pusht
def test_load_real_pusht_arrays_and_hashes():
    buf = load_zarr_replay_buffer(PUSHT, keys=["action", "state", "keypoint"])
    assert set(buf.data) == {"action", "state", "keypoint"}
    assert buf.n_episodes == 206
    assert buf.n_steps == 25650
    assert buf.episode_lengths.min() == 49 and buf.episode_lengths.max() == 246
    assert buf.data["action"].shape == (25650, 2) and buf.data["action"].dtype == np.float32
    assert buf.data["state"].shape == (25650, 5) and buf.data["state"].dtype == np.float32
    assert buf.data["keypoint"].shape == (25650, 9, 2) and buf.data["keypoint"].dtype == np.float32
    assert _md5_12(buf.data["action"]) == "5d7db19eafe1"
    assert _md5_12(buf.data["state"]) == "a94d914f1745"
    assert _md5_12(buf.data["keypoint"]) == "614c516e7cd3"
    assert buf.episode_ends.dtype == np.int64
    assert _md5_12(buf.episode_ends) == "c88b56c9af8c"


@needs_pusht_small
def test_uint8_image_is_loaded_unchanged():
    buf = load_zarr_replay_buffer(PUSHT_SMALL, keys=["img"])
    img = buf.data["img"]
    assert img.shape == (763, 96, 96, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, zarr.open_group(str(PUSHT_SMALL), mode="r")["data/img"][:])


@needs_pusht
def test_float_image_converted_to_uint8_chunkwise(tmp_path):
    # Real float32 frames (one stored chunk of the big array, not the 2.8 GB whole), plus off-integer and
    # out-of-range values, in chunks of 16 rows with a partial last chunk.
    real = zarr.open_group(str(PUSHT), mode="r")["data/img"][:40]
    assert real.dtype == np.float32 and np.all(real == np.rint(real))
    rng = np.random.default_rng(0)
    noisy = real + rng.uniform(-0.45, 0.45, real.shape).astype(np.float32)
    noisy[0, 0, 0] = [-3.0, 255.6, 300.0]
    imgs = np.concatenate([real, noisy])
    _write_zarr(tmp_path / "f.zarr", {"data/img": imgs, "meta/episode_ends": np.array([40, 80])}, chunk_rows=16)

    out = load_zarr_replay_buffer(tmp_path / "f.zarr").data["img"]
    assert out.dtype == np.uint8 and out.shape == imgs.shape
    np.testing.assert_array_equal(out[:40], real.astype(np.uint8))
    expected = real.astype(np.uint8)
    expected[0, 0, 0] = [0, 255, 255]  # clipped below and above
    np.testing.assert_array_equal(out[40:], expected)  # noise below 0.5 rounds away
    np.testing.assert_array_equal(out, np.clip(np.rint(imgs), 0, 255).astype(np.uint8))


@needs_pusht_small
def test_save_load_round_trip(tmp_path):
    src = load_zarr_replay_buffer(PUSHT_SMALL, keys=["img", "state", "action"])
    buf = ReplayBuffer(data=dict(src.data), episode_ends=np.array([100, 400, 763]))
    target = tmp_path / "out" / "rt.zarr"
    save_zarr_replay_buffer(target, buf)
    # Atomic write: only the target is left in its directory, and it is zarr format 2.
    assert [p.name for p in target.parent.iterdir()] == ["rt.zarr"]
    assert json.loads((target / "data" / "img" / ".zarray").read_text())["zarr_format"] == 2
    back = load_zarr_replay_buffer(target)
    assert back.data.keys() == buf.data.keys()
    np.testing.assert_array_equal(back.episode_ends, buf.episode_ends)
    for key in buf.data:
        assert back.data[key].dtype == buf.data[key].dtype
        np.testing.assert_array_equal(back.data[key], buf.data[key])

    small = ReplayBuffer(data={"action": buf.data["action"][:5]}, episode_ends=np.array([2, 5]))
    with pytest.raises(FileExistsError, match="rt.zarr already exists"):
        save_zarr_replay_buffer(target, small)
    save_zarr_replay_buffer(target, small, overwrite=True)
    assert [p.name for p in target.parent.iterdir()] == ["rt.zarr"]
    again = load_zarr_replay_buffer(target)
    assert set(again.data) == {"action"} and again.n_steps == 5
    np.testing.assert_array_equal(again.data["action"], buf.data["action"][:5])


def test_load_errors(tmp_path):
    missing = tmp_path / "nope.zarr"
    with pytest.raises(DatasetError, match=f"^dataset not found: {missing}$"):
        load_zarr_replay_buffer(missing)

    no_meta = tmp_path / "no_meta.zarr"
    _write_zarr(no_meta, {"data/action": np.zeros((4, 2), np.float32)})
    with pytest.raises(DatasetError, match=f"^{no_meta} has no meta/episode_ends: not a replay-buffer zarr$"):
        load_zarr_replay_buffer(no_meta)

    good = tmp_path / "good.zarr"
    arrays = {"data/action": np.zeros((4, 2), np.float32), "data/state": np.zeros((4, 5), np.float32)}
    _write_zarr(good, {**arrays, "meta/episode_ends": np.array([1, 4])})
    with pytest.raises(DatasetError, match=rf"^{good}: no array data/img \(has: action, state\)$"):
        load_zarr_replay_buffer(good, keys=["action", "img"])

    bad_len = tmp_path / "bad_len.zarr"
    _write_zarr(bad_len, {**arrays, "meta/episode_ends": np.array([1, 3])})
    with pytest.raises(DatasetError, match=rf"^{bad_len}: data/action has 4 rows but episode_ends\[-1\] = 3$"):
        load_zarr_replay_buffer(bad_len)

    not_zarr = tmp_path / "plain_dir"
    not_zarr.mkdir()
    with pytest.raises(DatasetError, match="not a zarr group"):
        load_zarr_replay_buffer(not_zarr)
    assert issubclass(DatasetError, ValueError)


# ----------------------------------------------------------------------------------------------- split


def test_episode_split_pusht_sizes():
    train, val = episode_split(206, 0.02)
    assert val.sum() == 4 and train.sum() == 202
    assert not np.any(train & val)

    train90, val90 = episode_split(206, 0.02, max_train_episodes=90)
    assert train90.sum() == 90
    np.testing.assert_array_equal(val90, val)
    assert not np.any(train90 & val90)
    assert np.all(train90 <= train)  # subsampled from the train set

    # Deterministic for a seed; another seed gives another split.
    t2, v2 = episode_split(206, 0.02, max_train_episodes=90)
    np.testing.assert_array_equal(t2, train90)
    np.testing.assert_array_equal(v2, val90)
    assert not np.array_equal(episode_split(206, 0.02, seed=0)[1], val)


def test_episode_split_matches_reference_draws():
    # The reference get_val_mask/downsample_mask, spelled out.
    rng = np.random.default_rng(42)
    val_idx = rng.choice(206, size=4, replace=False)
    train_idx = np.setdiff1d(np.arange(206), val_idx)
    keep = train_idx[np.random.default_rng(42).choice(len(train_idx), size=90, replace=False)]
    train, val = episode_split(206, 0.02, max_train_episodes=90)
    np.testing.assert_array_equal(np.nonzero(val)[0], np.sort(val_idx))
    np.testing.assert_array_equal(np.nonzero(train)[0], np.sort(keep))


def test_episode_split_edge_cases():
    train, val = episode_split(10, 0.0)
    assert val.sum() == 0 and train.sum() == 10
    assert episode_split(10, 0.01)[1].sum() == 1  # at least one val episode
    assert episode_split(3, 0.99)[1].sum() == 2  # at least one train episode
    assert episode_split(10, 0.2, max_train_episodes=100)[0].sum() == 8  # no-op when already smaller


# ----------------------------------------------------------------------------------------------- windows


def _reference_windows(episode_ends, horizon, pad_before, pad_after, episode_mask, array):
    """The reference SequenceSampler (create_indices + sample_sequence), one window at a time."""
    out = []
    for i in range(len(episode_ends)):
        if not episode_mask[i]:
            continue
        start_idx = 0 if i == 0 else int(episode_ends[i - 1])
        end_idx = int(episode_ends[i])
        episode_length = end_idx - start_idx
        for idx in range(-pad_before, episode_length - horizon + pad_after + 1):
            buffer_start = max(idx, 0) + start_idx
            buffer_end = min(idx + horizon, episode_length) + start_idx
            sample_start = buffer_start - (idx + start_idx)
            sample_end = horizon - ((idx + horizon + start_idx) - buffer_end)
            sample = array[buffer_start:buffer_end]
            data = np.zeros((horizon,) + array.shape[1:], dtype=array.dtype)
            data[:sample_start] = sample[0]
            data[sample_end:] = sample[-1]
            data[sample_start:sample_end] = sample
            out.append(data)
    return np.stack(out) if out else np.zeros((0, horizon) + array.shape[1:], array.dtype)


def test_window_counts_per_episode():
    ends = np.array([5, 6, 16, 19])  # lengths 5, 1, 10, 3
    lengths = np.diff(ends, prepend=0)
    for horizon, pad_before, pad_after in [(1, 0, 0), (4, 0, 0), (4, 1, 7), (16, 1, 7), (8, 3, 2)]:
        table = window_index_table(ends, horizon, pad_before, pad_after)
        assert table.dtype == np.int32 and table.shape[1] == horizon
        per_ep = np.maximum(lengths - horizon + pad_before + pad_after + 1, 0)
        assert len(table) == per_ep.sum()
        # Windows come in episode order and never leave their episode.
        episode_of_row = np.searchsorted(ends, table, side="right")
        assert np.all(episode_of_row == episode_of_row[:, :1])
        np.testing.assert_array_equal(np.bincount(episode_of_row[:, 0], minlength=4), per_ep)
    mask = np.array([True, False, True, False])
    assert len(window_index_table(ends, 4, 1, 7, episode_mask=mask)) == (5 - 4 + 9) + (10 - 4 + 9)
    assert window_index_table(ends, 30).shape == (0, 30)


def test_window_table_matches_reference_sampler():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n_ep = int(rng.integers(1, 6))
        ends = np.cumsum(rng.integers(1, 13, n_ep))
        horizon = int(rng.integers(1, 9))
        # The reference indexes an empty slice when a pad reaches a whole horizon; stay within what it supports.
        pad_before = int(rng.integers(0, horizon))
        pad_after = int(rng.integers(0, horizon))
        mask = rng.random(n_ep) < 0.7
        array = rng.normal(size=(int(ends[-1]), 3)).astype(np.float32)
        table = window_index_table(ends, horizon, pad_before, pad_after, episode_mask=mask)
        expected = _reference_windows(ends, horizon, pad_before, pad_after, mask, array)
        assert table.shape == expected.shape[:2]
        np.testing.assert_array_equal(array[table], expected)


# ----------------------------------------------------------------------------------------------- Push-T


@needs_pusht
def test_load_pusht_keypoint_skips_images(monkeypatch):
    def no_images(arr):
        raise AssertionError("keypoint loading decoded an image array")

    monkeypatch.setattr(rb, "_read_image_uint8", no_images)
    buf = load_pusht(PUSHT, "keypoint")
    assert set(buf.data) == {"obs", "action"}
    assert buf.data["obs"].shape == (25650, 20) and buf.data["obs"].dtype == np.float32
    assert buf.data["action"].shape == (25650, 2) and buf.data["action"].dtype == np.float32
    assert buf.n_episodes == 206
    raw = load_zarr_replay_buffer(PUSHT, keys=["keypoint", "state"])
    np.testing.assert_array_equal(buf.data["obs"][:, :18], raw.data["keypoint"].reshape(-1, 18))
    np.testing.assert_array_equal(buf.data["obs"][:, 18:], raw.data["state"][:, :2])


@needs_pusht_small
def test_load_pusht_image():
    buf = load_pusht(PUSHT_SMALL, "image")
    assert set(buf.data) == {"image", "agent_pos", "action"}
    assert buf.data["image"].shape == (763, 96, 96, 3) and buf.data["image"].dtype == np.uint8
    assert buf.data["agent_pos"].shape == (763, 2) and buf.data["agent_pos"].dtype == np.float32
    assert buf.data["action"].shape == (763, 2)
    state = zarr.open_group(str(PUSHT_SMALL), mode="r")["data/state"][:]
    np.testing.assert_array_equal(buf.data["agent_pos"], state[:, :2])
    with pytest.raises(ValueError, match="obs_type 'rgb'"):
        load_pusht(PUSHT_SMALL, "rgb")
