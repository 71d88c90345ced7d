"""Scripted robosuite experts through ``tools/make_demos.py --task=lift|square``. The smoke runs (marker
``robosuite``) need the robosuite interpreter: ``python -m envs.robosuite_setup`` (the README's test command runs
it first) or $DP_JAX_ROBOSUITE_PYTHON."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from dp_jax.data import robomimic
from envs.robosuite_setup import has_robosuite, robosuite_python

REPO_ROOT = Path(__file__).resolve().parents[1]
PYTHON = robosuite_python()


@pytest.fixture(scope="module")
def robosuite_interpreter():
    assert has_robosuite(PYTHON), (
        f"no robosuite in {PYTHON}: run python -m envs.robosuite_setup (or set DP_JAX_ROBOSUITE_PYTHON)"
    )


def _make_demos(*args: str, python: str = PYTHON) -> subprocess.CompletedProcess:
    env = dict(os.environ, DP_JAX_ROBOSUITE_PYTHON=python)
    cmd = [sys.executable, str(REPO_ROOT / "tools" / "make_demos.py"), *args]
    return subprocess.run(cmd, check=False, capture_output=True, text=True, env=env, cwd=REPO_ROOT)


@pytest.mark.robosuite
@pytest.mark.usefixtures("robosuite_interpreter")
def test_lift_expert_writes_a_robomimic_file(tmp_path):
    out = tmp_path / "lift.hdf5"
    run = _make_demos("--task=lift", "--n=2", f"--out={out}", "--seed=3")
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["n_episodes"] == 2 and summary["failures_left_out"] == summary["episodes_simulated"] - 2
    with h5py.File(out) as f:
        assert f["data"].attrs["n_failed"] == summary["failures_left_out"]
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "Lift"
        assert 3 <= f["data/demo_0"].attrs["seed"] < f["data/demo_1"].attrs["seed"]
        assert [n.decode() for n in f["mask/valid"][()]] == ["demo_1"] and len(f["mask/train"]) == 1
        states = f["data/demo_0/states"][()]
    train = robomimic.load_robomimic(out, filter_key="train")
    both = robomimic.load_robomimic(out)
    assert train.n_episodes == 1 and both.n_episodes == 2
    shapes = {k: v.shape[1:] for k, v in both.data.items()}
    assert shapes == {
        "action": (7,),
        "actions_delta": (7,),
        "object": (10,),
        "robot0_eef_pos": (3,),
        "robot0_eef_quat": (4,),
        "robot0_gripper_qpos": (2,),
    }
    assert len(states) == both.episode_lengths[0]
    actions = both.data["action"]
    assert np.all(np.abs(actions[:, 6]) == 1) and np.all(np.linalg.norm(actions[:, 3:6], axis=1) <= np.pi + 1e-6)
    assert np.all(np.abs(both.data["actions_delta"]) <= 1)
    back = robomimic.rot6d_to_abs_actions(robomimic.abs_actions_to_rot6d(actions))
    np.testing.assert_allclose(back[:, :3], actions[:, :3], atol=1e-5)
    # The cube ends lifted: the last commanded position is well above the first (the table).
    assert actions[both.episode_ends[0] - 1, 2] > both.data["object"][0, 2] + 0.1
    # Parallel workers keep the same episodes: the first n successes in seed order, bitwise (and uncompressed).
    out2 = tmp_path / "lift_parallel.hdf5"
    run = _make_demos("--task=lift", "--n=2", f"--out={out2}", "--seed=3", "--workers=2", "--compression=none")
    assert run.returncode == 0, run.stderr[-2000:]
    with h5py.File(out) as f, h5py.File(out2) as f2:
        assert (
            f["data/demo_0/obs/object"].compression == "gzip" and f2["data/demo_0/obs/object"].compression is None
        )
        assert f["data/demo_0/states"].compression == "gzip" and f2["data/demo_0/states"].compression is None
    parallel = robomimic.load_robomimic(out2)
    np.testing.assert_array_equal(parallel.data["action"], actions)
    np.testing.assert_array_equal(parallel.data["object"], both.data["object"])
    np.testing.assert_array_equal(parallel.episode_lengths, both.episode_lengths)


@pytest.mark.skipif(has_robosuite(sys.executable), reason="this interpreter has robosuite")
def test_make_demos_without_robosuite_fails_in_one_line(tmp_path):
    run = _make_demos("--task=square", "--n=1", f"--out={tmp_path / 'x.hdf5'}", python=sys.executable)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1 and sys.executable in lines[0] and "robosuite" in lines[0]
    assert not (tmp_path / "x.hdf5").exists()


def test_make_demos_images_only_for_robosuite_tasks(tmp_path):
    for flag in ("--images", "--compression=none"):
        run = _make_demos("--task=lift_mjx", flag, f"--out={tmp_path / 'x.zarr'}")
        last = run.stderr.strip().splitlines()[-1]
        assert run.returncode == 2 and "--images" in last and "--compression" in last, flag


def test_robosuite_processes_get_one_blas_thread_unless_set(tmp_path):
    """make_demos starts the expert (and so its worker pool) with the repository importable and one BLAS thread per
    process, keeping a count the caller set (envs.robosuite_setup.worker_env, shared with the evaluation workers)."""
    fake = tmp_path / "python"  # stands in for robosuite's interpreter: passes the import check, records its env
    fake.write_text(f'#!/bin/bash\n[ "$1" = -c ] && exit 0\nenv -0 > {tmp_path / "env"}\n')
    fake.chmod(0o755)
    threads = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    env = {k: v for k, v in os.environ.items() if k not in threads}
    env.update(DP_JAX_ROBOSUITE_PYTHON=str(fake), MKL_NUM_THREADS="3")
    cmd = [sys.executable, str(REPO_ROOT / "tools" / "make_demos.py"), "--task=square", "--n=1", "--workers=4"]
    run = subprocess.run([*cmd, f"--out={tmp_path / 'x.hdf5'}"], check=False, env=env, cwd=REPO_ROOT)
    assert run.returncode == 0
    seen = dict(item.split("=", 1) for item in (tmp_path / "env").read_text().split("\0") if item)
    assert [seen[v] for v in threads] == ["1", "1", "3"]
    assert seen["PYTHONPATH"] == str(REPO_ROOT)


@pytest.mark.robosuite
@pytest.mark.render
@pytest.mark.usefixtures("robosuite_interpreter")
def test_images_from_renders_the_recorded_states(tmp_path):
    """A live --images episode against the same episode's states rendered afterwards (--images_from): every other
    dataset is copied bitwise, and the images differ only where edges moved by the one physics step (2 ms) that a
    live step's kinematics lag its recorded state. Needs OpenGL (MUJOCO_GL=egl on a GPU, or osmesa)."""
    live, rendered = tmp_path / "live.hdf5", tmp_path / "rendered.hdf5"
    run = _make_demos("--task=lift", "--n=1", "--seed=3", "--images", f"--out={live}")
    assert run.returncode == 0, run.stderr[-2000:]
    with h5py.File(live, "r+") as f:  # as if recorded on another machine: its asset paths do not exist here
        demo = f["data/demo_0"]
        xml = demo.attrs["model_file"]
        assert xml.count("/robosuite/models/assets/") > 10
        demo.attrs["model_file"] = re.sub(r'file="[^"]*?/robosuite/', 'file="/elsewhere/robosuite/', xml)
    run = _make_demos("--task=lift", f"--images_from={live}", f"--out={rendered}")
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads(rendered.with_suffix(".json").read_text())
    assert summary["images_from"] == str(live) and summary["images"] and summary["n_episodes"] == 1
    assert summary["noisy_frames"] == 0 and json.loads(live.with_suffix(".json").read_text())["noisy_frames"] == 0
    with h5py.File(live) as a, h5py.File(rendered) as b:
        assert a["data"].attrs["env_args"] == b["data"].attrs["env_args"]
        x, y = a["data/demo_0"], b["data/demo_0"]
        assert x.attrs["seed"] == y.attrs["seed"] and x.attrs["model_file"] == y.attrs["model_file"]
        for key in ("actions", "actions_delta", "states", "rewards", "dones", "obs/object", "obs/robot0_eef_pos"):
            np.testing.assert_array_equal(x[key][()], y[key][()], err_msg=key)
        for key in ("obs/agentview_image", "obs/robot0_eye_in_hand_image"):
            diff = np.abs(x[key][()].astype(int) - y[key][()].astype(int))
            assert diff.shape == (len(x["actions"]), 84, 84, 3)
            assert (diff.max(-1) == 0).mean() > 0.9, key  # measured: 0.96 agentview, 0.93 eye-in-hand
            assert diff.mean(axis=(1, 2, 3)).max() < 1.5, key  # per frame, in 0..255 levels; measured < 0.65
    # A model this MuJoCo cannot load (as 3.3.0 rejects the "colorspace" that 3.3.7 writes): one line, no file.
    with h5py.File(live, "r+") as f:
        demo = f["data/demo_0"]
        demo.attrs["model_file"] = demo.attrs["model_file"].replace("<texture ", '<texture colourspace="x" ', 1)
    run = _make_demos("--task=lift", f"--images_from={live}", f"--out={tmp_path / 'broken.hdf5'}")
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and str(live) in lines[-1] and "does not load in MuJoCo" in lines[-1], lines[-3:]
    assert "colourspace" in lines[-1] and not (tmp_path / "broken.hdf5").exists()


def _robomimic_file(path: Path, env_name: str, demo: dict) -> Path:
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": env_name, "env_kwargs": {}})
        for key, value in demo.items():
            f.create_dataset(f"data/demo_0/{key}", data=value)
    return path


@pytest.mark.robosuite
@pytest.mark.usefixtures("robosuite_interpreter")
def test_images_from_rejects_other_files_in_one_line(tmp_path):
    out = tmp_path / "out.hdf5"
    lift = _robomimic_file(tmp_path / "lift.hdf5", "Lift", {"actions": np.zeros((3, 7))})
    run = _make_demos("--task=square", f"--images_from={lift}", f"--out={out}")
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1 and str(lift) in lines[0] and "Lift" in lines[0]
    run = _make_demos("--task=lift", f"--images_from={lift}", f"--out={out}")
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1 and "data/demo_0 has no actions_delta" in lines[0]
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_images_from_takes_no_simulation_options(tmp_path):
    lift = _robomimic_file(tmp_path / "lift.hdf5", "Lift", {"actions": np.zeros((3, 7))})
    run = _make_demos("--task=lift", f"--images_from={lift}", "--n=5", "--seed=1", f"--out={tmp_path / 'o.hdf5'}")
    assert run.returncode == 2 and "--n, --seed do not apply" in run.stderr.strip().splitlines()[-1]
    run = _make_demos("--task=lift", f"--images_from={tmp_path / 'none.hdf5'}", f"--out={tmp_path / 'o.hdf5'}")
    assert run.returncode == 2 and "none.hdf5: no such file" in run.stderr.strip().splitlines()[-1]


@pytest.mark.robosuite
@pytest.mark.render
@pytest.mark.usefixtures("robosuite_interpreter")
def test_render_check_compares_first_and_later_envs(tmp_path):
    """benchmarks/robosuite_render_check.py: two envs made together, then again one at a time, give the same camera
    images (seeded envs), and the demos' rendering of the recorded states differs from them only by the one physics
    step (measured here: at most 4 levels at reset, means below 0.2)."""
    out = tmp_path / "check.json"
    cmd = [PYTHON, str(REPO_ROOT / "benchmarks" / "robosuite_render_check.py"), "--workers=2", "--steps=3"]
    run = subprocess.run([*cmd, f"--out={out}"], check=False, capture_output=True, text=True, cwd=REPO_ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert [(r["process"], r["seed"]) for r in rows] == [(0, 100000), (1, 100001)]
    for r in rows:
        for cam in ("agentview_image", "robot0_eye_in_hand_image"):
            assert r[f"first_{cam}_max"] == 0, (r["seed"], cam)
            assert r[f"rendered_{cam}_max_at_reset"] <= 8 and r[f"rendered_{cam}_mean"] < 1.5, (r["seed"], cam)
