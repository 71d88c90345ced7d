"""RLDS through tensorflow-datasets: a small RLDS dataset built locally with tfds, read back step for step.

Needs the ``rlds`` extra (TensorFlow); marked ``rlds`` and deselected by the default test command.
Run with ``python -m pytest -m rlds tests/test_formats_rlds.py``.
"""

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")
tf = pytest.importorskip("tensorflow")

from dp_jax.data import formats
from dp_jax.data.replay_buffer import DatasetError, load_zarr_replay_buffer
from dp_jax.data.rlds import load_rlds

pytestmark = pytest.mark.rlds

LENGTHS = (5, 8, 3)


def _episodes():
    rng = np.random.default_rng(0)
    out = []
    for n in LENGTHS:
        out.append(
            {
                "image": rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8),
                "state": rng.normal(size=(n, 3)).astype(np.float32),
                "action": rng.normal(size=(n, 2)).astype(np.float32),
                "reward": rng.normal(size=n).astype(np.float32),
            }
        )
    return out


class TinyRlds(tfds.core.GeneratorBasedBuilder):
    """Three episodes in the RLDS step layout: observation {image (PNG), state}, action, reward, is_* flags."""

    VERSION = tfds.core.Version("1.0.0")

    def _info(self):
        step = {
            "observation": {
                "image": tfds.features.Image(shape=(16, 16, 3)),
                "state": tfds.features.Tensor(shape=(3,), dtype=np.float32),
            },
            "action": tfds.features.Tensor(shape=(2,), dtype=np.float32),
            "reward": tfds.features.Scalar(dtype=np.float32),
            "is_first": tfds.features.Scalar(dtype=np.bool_),
            "is_last": tfds.features.Scalar(dtype=np.bool_),
            "is_terminal": tfds.features.Scalar(dtype=np.bool_),
            "language_instruction": tfds.features.Text(),
        }
        return tfds.core.DatasetInfo(
            builder=self, features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset(step)})
        )

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for i, ep in enumerate(_episodes()):
            n = len(ep["action"])
            steps = [
                {
                    "observation": {"image": ep["image"][t], "state": ep["state"][t]},
                    "action": ep["action"][t],
                    "reward": ep["reward"][t],
                    "is_first": t == 0,
                    "is_last": t == n - 1,
                    "is_terminal": t == n - 1,
                    "language_instruction": "push the block",
                }
                for t in range(n)
            ]
            yield f"episode_{i}", {"steps": steps}


@pytest.fixture(scope="module")
def rlds_dir(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("tfds")
    builder = TinyRlds(data_dir=str(data_dir))
    builder.download_and_prepare()
    return data_dir / "tiny_rlds" / "1.0.0"


def test_rlds_episodes_match_every_step(rlds_dir):
    expected = _episodes()
    buf = load_rlds(rlds_dir)
    assert sorted(buf.data) == ["action", "image", "state"]  # numeric fields; is_*, reward and text left out
    # TFDS may store examples in any order; match episodes by their first action.
    order = [
        next(i for i, e in enumerate(expected) if np.array_equal(e["action"][0], buf.data["action"][s.start]))
        for s in map(buf.episode_slice, range(buf.n_episodes))
    ]
    assert sorted(order) == [0, 1, 2]
    np.testing.assert_array_equal(buf.episode_lengths, [LENGTHS[i] for i in order])
    for e, i in enumerate(order):
        s = buf.episode_slice(e)
        for key in ("image", "state", "action"):
            assert buf.data[key].dtype == expected[i][key].dtype
            np.testing.assert_array_equal(buf.data[key][s], expected[i][key])  # PNG images: lossless
    with_reward = load_rlds(rlds_dir, {"reward": "reward", "a": "action"})
    assert with_reward.data["reward"].shape == (sum(LENGTHS),)


def test_rlds_to_zarr_and_errors(rlds_dir, tmp_path):
    buf = formats.load_dataset("rlds", rlds_dir)
    formats.save_dataset("zarr", tmp_path / "copy.zarr", buf)
    again = load_zarr_replay_buffer(tmp_path / "copy.zarr")
    for key, value in buf.data.items():
        np.testing.assert_array_equal(again.data[key], value)
    with pytest.raises(DatasetError, match=r"features\.json: no feature 'observation\.depth'"):
        load_rlds(rlds_dir, {"depth": "observation.depth"})
    with pytest.raises(DatasetError, match="not a TFDS dataset directory"):
        load_rlds(tmp_path)
