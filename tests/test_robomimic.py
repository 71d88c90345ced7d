"""robomimic tasks: the hdf5 reader on files written here (filter keys, images, one-line errors), absolute-action
rot6d conversion against scipy, the configs, and a training smoke run from a robomimic-format file."""

from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dp_jax import datasets, robomimic_config
from dp_jax.data import robomimic
from dp_jax.data.replay_buffer import DatasetError

REPO = Path(__file__).resolve().parents[1]
LOWDIM = {"object": 14, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def random_abs_actions(rng, n: int, n_arms: int = 1) -> np.ndarray:
    """(n, 7 * n_arms): positions, rotation vectors with angles below pi - 0.01 (unique axis-angle), grippers."""
    arms = []
    for _ in range(n_arms):
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        angle = rng.uniform(0, np.pi - 0.01, (n, 1))
        arms.append(
            np.concatenate([rng.uniform(-0.5, 0.5, (n, 3)), axis * angle, rng.choice([-1.0, 1.0], (n, 1))], 1)
        )
    return np.concatenate(arms, axis=1)


def write_robomimic(path: Path, lengths=(12, 9, 15, 10), images: bool = False, seed: int = 0) -> dict:
    """A robomimic-layout file: data/demo_i/{obs/*, actions (absolute), states}, mask/{train, valid}.
    Returns {demo name: {field: array}} as written."""
    rng = np.random.default_rng(seed)
    written = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = '{"env_name": "NutAssemblySquare"}'
        for i, n in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            fields = {f"obs/{k}": rng.normal(size=(n, d)) for k, d in LOWDIM.items()}
            if images:
                for k in robomimic_config.IMAGE_KEYS:
                    fields[f"obs/{k}"] = rng.integers(0, 256, (n, 84, 84, 3), dtype=np.uint8)
            fields["actions"] = random_abs_actions(rng, n)
            fields["states"] = rng.normal(size=(n, 30))
            for name, arr in fields.items():
                g.create_dataset(name, data=arr)
            g.attrs["num_samples"] = n
            written[f"demo_{i}"] = fields
        names = [f"demo_{i}" for i in range(len(lengths))]
        f.create_dataset("mask/train", data=np.array(names[:-1], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(names[-1:], dtype="S"))
    return written


@pytest.fixture
def lowdim_file(tmp_path):
    path = tmp_path / "low_dim_abs.hdf5"
    return path, write_robomimic(path)


def test_reader_filter_keys_and_images(tmp_path):
    path = tmp_path / "image.hdf5"
    written = write_robomimic(path, lengths=(5, 4, 6), images=True)
    keys = {"agentview_image": "obs.agentview_image", "robot0_eef_pos": "obs.robot0_eef_pos", "action": "actions"}
    full = robomimic.load_robomimic(path, keys)
    assert full.episode_lengths.tolist() == [5, 4, 6]
    assert full.data["agentview_image"].dtype == np.uint8
    np.testing.assert_array_equal(full.data["agentview_image"][5:9], written["demo_1"]["obs/agentview_image"])
    train = robomimic.load_robomimic(path, keys, filter_key="train")
    valid = robomimic.load_robomimic(path, keys, filter_key="valid")
    assert train.episode_lengths.tolist() == [5, 4] and valid.episode_lengths.tolist() == [6]
    np.testing.assert_array_equal(valid.data["action"], written["demo_2"]["actions"])
    with pytest.raises(DatasetError, match="no filter key mask/20_percent"):
        robomimic.load_robomimic(path, keys, filter_key="20_percent")


def test_rot6d_round_trip_against_scipy():
    rng = np.random.default_rng(1)
    for n_arms in (1, 2):
        actions = random_abs_actions(rng, 200, n_arms)
        rot6d = robomimic.abs_actions_to_rot6d(actions)
        assert rot6d.shape == (200, 10 * n_arms)
        for a in range(n_arms):
            arm, out = actions[:, 7 * a : 7 * a + 7], rot6d[:, 10 * a : 10 * a + 10]
            reference = Rotation.from_rotvec(arm[:, 3:6]).as_matrix()[:, :2, :].reshape(-1, 6)  # float64
            np.testing.assert_allclose(out[:, 3:9], reference, atol=2e-6)
            np.testing.assert_allclose(out[:, :3], arm[:, :3], atol=1e-7)
            np.testing.assert_array_equal(out[:, 9], arm[:, 6])
        back = robomimic.rot6d_to_abs_actions(rot6d)
        np.testing.assert_allclose(back, actions, atol=2e-4)  # float32 axis-angle near pi is the loosest
    # A policy's 6D output is not orthonormal; converting back projects it onto a rotation.
    noisy = rot6d[:, :10] + rng.normal(scale=0.05, size=(200, 10)) * np.r_[np.zeros(3), np.ones(6), 0]
    back = robomimic.rot6d_to_abs_actions(noisy)
    m = Rotation.from_rotvec(back[:, 3:6]).as_matrix()
    rows = noisy[:, 3:6] / np.linalg.norm(noisy[:, 3:6], axis=1, keepdims=True)
    np.testing.assert_allclose(m[:, 0], rows, atol=1e-5)
    assert robomimic.abs_action_identity_dims(2) == tuple(range(3, 10)) + tuple(range(13, 20))
    with pytest.raises(ValueError, match="multiple of 7"):
        robomimic.abs_actions_to_rot6d(np.zeros((3, 8)))


def test_malformed_files_give_one_line_errors(tmp_path):
    keys = {"robot0_eef_pos": "obs.robot0_eef_pos", "action": "actions"}
    cases = {}
    cases["missing"] = tmp_path / "nope.hdf5"
    cases["not_hdf5"] = tmp_path / "text.hdf5"
    cases["not_hdf5"].write_text("hello")
    cases["no_data"] = tmp_path / "no_data.hdf5"
    with h5py.File(cases["no_data"], "w") as f:
        f.create_group("something")
    cases["no_obs_key"] = tmp_path / "no_obs_key.hdf5"
    write_robomimic(cases["no_obs_key"])
    with h5py.File(cases["no_obs_key"], "a") as f:
        del f["data/demo_2/obs/robot0_eef_pos"]
    cases["lengths"] = tmp_path / "lengths.hdf5"
    write_robomimic(cases["lengths"])
    with h5py.File(cases["lengths"], "a") as f:
        del f["data/demo_1/actions"]
        f["data/demo_1/actions"] = np.zeros((3, 7))
    expected = {
        "missing": "dataset not found",
        "not_hdf5": "not an hdf5 file",
        "no_data": "no group 'data'",
        "no_obs_key": "data/demo_2: no dataset 'obs/robot0_eef_pos'",
        "lengths": "data/demo_1: actions has 3 rows but the episode has length 9",
    }
    for name, path in cases.items():
        with pytest.raises(DatasetError, match=expected[name]) as err:
            robomimic.load_robomimic(path, keys)
        assert "\n" not in str(err.value), name


def test_configs_variants_and_missing_dataset(tmp_path):
    import importlib

    for task in ("square", "can"):
        module = importlib.import_module(f"configs.{task}")
        for variant in module.VARIANTS:
            c = module.get_config(variant)
            assert (c.n_obs_steps, c.n_action_steps, c.horizon, tuple(c.policy.crop_shape)) == (2, 8, 16, (76, 76))
        image, lowdim = module.get_config(), module.get_config("lowdim_mh")
        assert image.policy.image_keys == robomimic_config.IMAGE_KEYS and image.train.batch_size == 64
        assert tuple(image.policy.unet.down_dims) == (512, 1024, 2048)
        assert image.policy.unet.diffusion_step_embed_dim == 128 and image.optim.learning_rate == 1e-4
        assert lowdim.train.batch_size == 256 and tuple(lowdim.policy.unet.down_dims) == (256, 512, 1024)
        assert (image.eval.max_steps, lowdim.eval.max_steps) == (400, 500)
        assert "/mh/" in lowdim.dataset.path and image.eval.first_seed == 100_000
    lift = importlib.import_module("configs.lift")
    assert lift.get_config().task == "lift_mjx"  # the MJX default stays
    assert lift.get_config("robomimic_image_transformer").eval.robosuite.env_name == "Lift"

    square = importlib.import_module("configs.square").get_config()
    square.dataset.path = str(tmp_path / "missing.hdf5")
    with pytest.raises(DatasetError) as err:
        datasets.load_training_data(square)
    msg = str(err.value)
    assert "\n" not in msg and "robomimic.github.io" in msg and "--config.dataset.path" in msg
    assert "python tools/make_demos.py --task=square" in msg
    can = robomimic_config.make_config("can", "smoke")
    can.dataset.path = str(tmp_path / "missing.hdf5")
    with pytest.raises(DatasetError) as err:
        datasets.load_training_data(can)
    assert "robomimic.github.io" in str(err.value) and "make_demos" not in str(err.value)  # no Can expert


def test_training_data_normalizes_positions_only(lowdim_file):
    path, written = lowdim_file
    c = robomimic_config.make_config("square", "smoke")
    c.dataset.path = str(path)
    data = datasets.load_training_data(c)
    assert data.action_dim == 10 and data.buffer.data["object"].dtype == np.float32
    first = written["demo_0"]["actions"]
    np.testing.assert_allclose(
        data.buffer.data["action"][: len(first)], robomimic.abs_actions_to_rot6d(first), atol=1e-6
    )
    a = data.stats["action"]
    np.testing.assert_array_equal(a["scale"][3:], 1.0)
    np.testing.assert_array_equal(a["offset"][3:], 0.0)
    pos = data.buffer.data["action"][:, :3] * a["scale"][:3] + a["offset"][:3]
    np.testing.assert_allclose([pos.min(), pos.max()], [-1, 1], atol=1e-5)
    np.testing.assert_array_equal(data.stats["robot0_eef_quat"]["scale"], 1.0)
    c.dataset.filter_key = "valid"
    assert datasets.load_training_data(c).buffer.n_episodes == 1


@pytest.mark.slow  # 55 s on 2 idle cores, 125 s when shared: over the default suite's budget
def test_train_smoke_from_robomimic_file(lowdim_file, tmp_path):
    from dp_jax import train

    path, _ = lowdim_file
    c = robomimic_config.make_config("square", "smoke")
    c.dataset.path = str(path)
    summary = train.train_and_evaluate(c, tmp_path / "run")
    assert summary["train_steps"] == 10
    assert (tmp_path / "run" / "checkpoints" / "10").exists()
