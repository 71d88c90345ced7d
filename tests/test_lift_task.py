"""Lift as a training task (envs/lift_mjx/task.py, configs/lift.py): demos on first use, buffer, rollout env."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import re
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import dp_jax
from dp_jax import datasets
from dp_jax.data.replay_buffer import load_zarr_replay_buffer
from dp_jax.rollout import BatchedEnv
from envs.lift_mjx import OBS_DIM, OBS_KEYS, task
from envs.lift_mjx import model as lift_model

REPO = Path(__file__).resolve().parents[1]
N_DEMOS = 3


def load_config(name: str, variant: str | None = None):
    spec = importlib.util.spec_from_file_location(f"config_{name}", REPO / "configs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(variant)


def _mtimes(path: Path) -> dict:
    files = [path / "meta" / "episode_ends", path / "data" / "obs", task.summary_path(path)]
    return {str(f): f.stat().st_mtime_ns for f in files}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """(path, what ensure_demos printed) for N_DEMOS freshly generated expert demos."""
    path = tmp_path_factory.mktemp("lift") / f"lift_{N_DEMOS}.zarr"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        returned = task.ensure_demos(path, N_DEMOS, seed=0)
    assert returned == path
    return path, out.getvalue()


def test_ensure_demos_generates_then_reuses(demos, capsys):
    path, printed = demos
    summary = json.loads(task.summary_path(path).read_text())
    assert summary["n_episodes"] == N_DEMOS and summary["seed"] == 0
    lines = printed.strip().splitlines()
    assert len(lines) == 1 and "expert success rate" in lines[0] and str(path) in lines[0], printed
    assert load_zarr_replay_buffer(path, keys=["obs"]).n_episodes == N_DEMOS

    before = _mtimes(path)
    t0 = time.time()
    assert task.ensure_demos(path, N_DEMOS, seed=0) == path
    assert task.ensure_demos(path, N_DEMOS - 1, seed=0) == path  # fewer wanted: the file still serves
    assert time.time() - t0 < 1.0
    assert _mtimes(path) == before  # not regenerated
    assert capsys.readouterr().out == ""


def test_incomplete_or_short_datasets_are_not_reused(demos, tmp_path):
    path, _ = demos
    assert task._existing_episodes(path) == N_DEMOS  # ensure_demos(path, N_DEMOS + 1) would regenerate
    copy = tmp_path / path.name  # a zarr without its summary: an interrupted generation
    shutil.copytree(path, copy)
    assert task._existing_episodes(copy) == 0
    assert task._existing_episodes(tmp_path / "missing.zarr") == 0


def test_load_lift(demos):
    path, _ = demos
    buffer = task.load_lift(path)
    raw = load_zarr_replay_buffer(path)
    assert set(buffer.data) == {"obs", "action"} and buffer.n_episodes == N_DEMOS
    n = buffer.n_steps
    assert buffer.data["obs"].shape == (n, OBS_DIM) == (n, 20) and buffer.data["obs"].dtype == np.float32
    assert buffer.data["action"].shape == (n, 10) and buffer.data["action"].dtype == np.float32
    np.testing.assert_array_equal(buffer.data["obs"], np.concatenate([raw.data[k] for k in OBS_KEYS], -1))
    np.testing.assert_array_equal(buffer.data["action"], raw.data["action"])
    assert set(np.unique(buffer.data["action"][:, 9])) == {-1.0, 1.0}  # gripper open, then closed
    first_two = task.load_lift(path, n_episodes=2)
    assert first_two.n_episodes == 2
    np.testing.assert_array_equal(first_two.data["obs"], buffer.data["obs"][: buffer.episode_ends[1]])
    with pytest.raises(datasets.DatasetError):
        task.load_lift(path, n_episodes=N_DEMOS + 1)


def test_initial_states_are_seeded_resets():
    states = task.initial_states(100_000, 3)
    again = task.initial_states(100_000, 3)
    jax.tree.map(np.testing.assert_array_equal, states, again)
    cube = np.asarray(states.data.qpos[:, 9:12])
    np.testing.assert_allclose(cube[:, 2], lift_model.CUBE_HALF, atol=1e-6)
    assert np.abs(cube[:, :2] - np.array(lift_model.CUBE_NOMINAL_XY)).max() <= 0.1 + 1e-6
    assert len({tuple(xy) for xy in cube[:, :2].round(6)}) == 3  # distinct episodes
    # Episode i is test seed first_seed + i: evaluating fewer episodes gives a prefix.
    shifted = task.initial_states(100_001, 3)  # same n: the compiled reset is reused
    np.testing.assert_array_equal(shifted.data.qpos[:2], states.data.qpos[1:])
    assert np.asarray(states.t).tolist() == [0, 0, 0]


def test_rollout_env_observe_and_reward(demos):
    path, _ = demos
    env = task.lift_env_for_rollout()
    assert isinstance(env, BatchedEnv)
    state = jax.tree.map(lambda x: x[0], task.initial_states(100_000, 3))

    obs = env.observe(state)
    assert set(obs) == {"obs"} and obs["obs"].shape == (OBS_DIM,) and obs["obs"].dtype == jnp.float32
    np.testing.assert_allclose(obs["obs"][12], lift_model.CUBE_HALF, atol=1e-6)  # cube_pos z: on the table
    reward, success = env.reward(state)
    assert reward.dtype == jnp.float32 and reward.shape == () and success.dtype == jnp.bool_
    assert float(reward) == 0.0 and not bool(success)

    # The last recorded state of a demo (10 steps after its first success): the cube is in the air.
    raw = load_zarr_replay_buffer(path, keys=["qpos", "obs"])
    last = int(raw.episode_ends[0]) - 1
    lifted = state.replace(
        data=dp_jax.sim_jit(mjx.forward)(
            task.default_env().mjx_model, state.data.replace(qpos=raw.data["qpos"][last])
        )
    )
    reward, success = env.reward(lifted)
    assert float(reward) == 1.0 and bool(success)
    # observe() of the recorded physics state reproduces the recorded observation (the policy's input).
    np.testing.assert_allclose(env.observe(lifted)["obs"], raw.data["obs"][last], atol=2e-5)


@pytest.mark.parametrize("variant", [None, "state", "cpu", "smoke"])
def test_config_variants(variant):
    c = load_config("lift", variant)
    datasets.check_config(c)  # the training loop's own checks (multiples of steps_per_call, horizons)
    assert c.task == "lift_mjx" and c.obs_type == "state"
    assert c.n_obs_steps + c.n_action_steps - 1 <= c.horizon and c.horizon % 4 == 0  # 2 U-Net downsamplings
    assert tuple(c.policy.lowdim_keys) == ("obs",) and tuple(c.policy.image_keys) == ()
    assert c.dataset.path == f"data/lift_mjx/lift_{c.dataset.n_demos}.zarr"
    assert c.eval.every_steps == 0 and 0 < c.eval.video_episodes <= c.eval.num_episodes
    assert c.train.num_steps % c.train.checkpoint_every == 0
    # Same layout as the Push-T config, so the training loop and evaluation read every field they expect.
    flat = lambda d, p="": {
        k for key, v in d.items() for k in (flat(v, f"{p}{key}.") if hasattr(v, "items") else [f"{p}{key}"])
    }
    # (key_map / cache_dir only describe recorded datasets in other formats; Lift makes its own zarr.)
    recorded_only = {
        k for k in flat(load_config("pusht")) if k.startswith(("dataset.key_map", "dataset.cache_dir"))
    }
    assert flat(load_config("pusht")) - recorded_only <= flat(c)
    assert flat(c) - flat(load_config("pusht")) == {"dataset.n_demos", "dataset.seed"}


def test_config_defaults_and_overrides():
    state, cpu, smoke = (load_config("lift", v) for v in ("state", "cpu", "smoke"))
    assert tuple(state.policy.unet.down_dims) == (256, 512, 1024) and state.train.batch_size == 256
    assert (state.horizon, state.n_obs_steps, state.n_action_steps) == (16, 2, 8)
    assert state.eval.num_episodes == 500 > cpu.eval.num_episodes > smoke.eval.num_episodes
    assert state.dataset.n_demos == 200 and state.dataset.max_train_episodes == 0
    # The default path follows n_demos (a lazy reference), an explicit path wins.
    state.dataset.n_demos = 50
    assert state.dataset.path == "data/lift_mjx/lift_50.zarr"
    state.dataset.path = "/data/mine.zarr"
    assert state.dataset.path == "/data/mine.zarr"
    with pytest.raises(ValueError, match="unknown variant"):
        load_config("lift", "image")


def test_embedded_default_trains_evaluates_and_writes_a_video(demos, tmp_path):
    """The README's first command at smoke size (on the demos the fixture generated through the same
    ensure_demos): training, MJX evaluation, video, and the printed success rate and output paths."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    path, workdir = demos[0], tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "dp_jax.train",
        "--config=configs/lift.py:smoke",
        f"--config.dataset.path={path}",
        f"--config.dataset.n_demos={N_DEMOS}",
        "--config.dataset.val_ratio=0.25",
        f"--workdir={workdir}",
    ]
    env = dict(os.environ, DP_JAX_PROGRESS="1")  # progress bars, as in a GPU run's log
    r = subprocess.run(cmd, check=False, cwd=root, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    # The bar carries the validation loss of the EMA weights, so a log of bars holds its curve.
    bar = r"train: 100%.*loss=\d\.\d{4}, val_loss_ema=\d+\.\d{4}, steps_per_s="
    assert re.search(bar, r.stderr), r.stderr[-2000:]
    assert "expert success rate" not in r.stdout + r.stderr, "the existing demos must be reused"
    result = json.loads((workdir / "eval_10" / "results.json").read_text())
    assert result["env"] == "lift_mjx" and result["n_episodes"] == 2
    assert f"success_rate {result['success_rate']:.3f} over 2 episodes (lift_mjx)" in r.stdout
    video = workdir / "eval_10" / "rollouts.mp4"
    assert video.stat().st_size > 1000
    import imageio.v3 as iio

    frames = iio.imread(video)
    assert frames.shape[1:] == (120, 160, 3) and len(frames) == 17  # the reset frame + 16 control steps
    assert str(workdir / "checkpoints") in r.stdout
