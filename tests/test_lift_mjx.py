"""MJX Lift: model facts, IK accuracy, scripted-expert success and demo files (envs/lift_mjx, tools/make_demos)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import dp_jax
from dp_jax import rotation
from dp_jax.data.replay_buffer import load_zarr_replay_buffer, save_zarr_replay_buffer
from envs.lift_mjx import OBS_DIM, OBS_KEYS, LiftEnv, forward_kinematics, make_rollout, solve_ik
from envs.lift_mjx import model as lift_model

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import make_demos

N_EPISODES = 64
N_STEPS = 55  # the longest scripted plan is 56 steps; success comes ~5 steps before its end


@pytest.fixture(scope="module")
def env():
    return LiftEnv()


@pytest.fixture(scope="module")
def rollout(env):
    out = make_rollout(env, N_STEPS)(jax.random.split(jax.random.PRNGKey(0), N_EPISODES))
    return jax.tree.map(np.asarray, out)


def test_model_facts(env):
    m = env.mj_model
    assert (m.nq, m.nv, m.nu) == (16, 15, 9)  # 7 arm + 2 fingers + free cube; 7 + 2 actuators
    arm = [m.joint(f"joint{i + 1}") for i in range(7)]
    np.testing.assert_allclose(
        [j.range for j in arm], np.stack([lift_model.JOINT_LOWER, lift_model.JOINT_UPPER], 1)
    )
    np.testing.assert_allclose([m.body(f"link{i + 1}").mass[0] for i in range(7)], lift_model.LINK_MASS)
    cube = m.geom("cube")
    np.testing.assert_allclose(cube.size, [0.025] * 3)
    np.testing.assert_allclose(m.body("cube").mass, 0.1)
    # Only three collision pairs, all explicit: cube-table and the two pads with the cube.
    assert m.npair == 3 and np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert env.n_substeps == 20 and env.dt == pytest.approx(0.005)


def test_forward_kinematics_matches_mujoco(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(lift_model.JOINT_LOWER, lift_model.JOINT_UPPER)
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        pos, rot, _, _ = forward_kinematics(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(pos, d.site("tcp").xpos, atol=2e-6)
        np.testing.assert_allclose(rot, d.site("tcp").xmat.reshape(3, 3), atol=2e-6)
    # The "ready" posture points the gripper straight down in front of the robot.
    pos, rot, _, _ = forward_kinematics(jnp.asarray(lift_model.HOME_QPOS, jnp.float32))
    np.testing.assert_allclose(pos, [0.3069, 0.0, 0.4869], atol=1e-3)
    np.testing.assert_allclose(rot, np.diag([1.0, -1.0, -1.0]), atol=1e-5)


def test_ik_reaches_random_reachable_targets():
    key_q, key_seed = jax.random.split(jax.random.PRNGKey(1))
    home = jnp.asarray(lift_model.HOME_QPOS, jnp.float32)
    q_true = jnp.clip(
        home + jax.random.uniform(key_q, (256, 7), minval=-0.6, maxval=0.6),
        lift_model.JOINT_LOWER + 0.05,
        lift_model.JOINT_UPPER - 0.05,
    )
    target_pos, target_rot, _, _ = jax.vmap(forward_kinematics)(q_true)
    seeds = home + jax.random.uniform(key_seed, (256, 7), minval=-0.1, maxval=0.1)
    q = dp_jax.sim_jit(jax.vmap(lambda s, p, r: solve_ik(s, p, r, 30)))(seeds, target_pos, target_rot)
    pos, rot, _, _ = jax.vmap(forward_kinematics)(q)
    pos_err = np.linalg.norm(np.asarray(pos - target_pos), axis=-1)
    rot_err = np.degrees(np.asarray(rotation.rotation_angle_between(rot, target_rot)))
    assert pos_err.max() < 2e-3, pos_err.max()
    assert rot_err.max() < 2.0, rot_err.max()
    assert np.all(q >= lift_model.JOINT_LOWER) and np.all(q <= lift_model.JOINT_UPPER)


def test_reset_randomises_cube_within_range(rollout):
    """The rollout's first observations are 64 random resets (env.reset inside the jitted rollout)."""
    cube = rollout["cube_pos"][:, 0]
    xy = cube[:, :2] - np.array(lift_model.CUBE_NOMINAL_XY)
    assert np.all(np.abs(xy) <= 0.1 + 1e-6) and xy.std(0).min() > 0.03
    yaw = np.asarray(rotation.quat_to_yaw(jnp.asarray(rollout["cube_quat"][:, 0])))
    assert yaw.std() > 1.0
    np.testing.assert_allclose(cube[:, 2], lift_model.CUBE_HALF, atol=1e-6)
    np.testing.assert_allclose(rollout["gripper_width"][:, 0, 0], 0.08, atol=1e-6)
    home_tcp = np.asarray(forward_kinematics(jnp.asarray(lift_model.HOME_QPOS, jnp.float32))[0])
    assert np.abs(rollout["eef_pos"][:, 0] - home_tcp).max() < 0.03  # +-0.02 rad posture noise


def test_observation_layout(rollout):
    b, t = N_EPISODES, N_STEPS
    dims = {
        "eef_pos": 3,
        "eef_rot6d": 6,
        "eef_quat": 4,
        "gripper_width": 1,
        "cube_pos": 3,
        "cube_quat": 4,
        "eef_to_cube": 3,
    }
    for k, d in dims.items():
        assert rollout[k].shape == (b, t, d), k
    assert rollout["obs"].shape == (b, t, OBS_DIM) == (b, t, 20)
    np.testing.assert_array_equal(rollout["obs"], np.concatenate([rollout[k] for k in OBS_KEYS], -1))
    assert rollout["action"].shape == (b, t, 10) and rollout["qpos"].shape == (b, t, 16)
    assert np.all(np.isfinite(rollout["obs"])) and np.all(np.isfinite(rollout["action"]))
    # eef_quat and eef_rot6d describe the same rotation.
    np.testing.assert_allclose(
        rotation.quat_to_rot6d(jnp.asarray(rollout["eef_quat"])), rollout["eef_rot6d"], atol=1e-5
    )


def test_expert_lifts_cube(env, rollout):
    success = rollout["success"]
    rate = success.any(1).mean()
    assert rate >= 0.95, rate
    # Lifted and still held at the end: the cube is above the success height between closed fingers.
    final_z = rollout["cube_pos"][:, -1, 2]
    held = (final_z > env.success_height) & (np.abs(rollout["gripper_width"][:, -1, 0] - 0.05) < 0.006)
    assert held.mean() >= 0.95
    # The demos vary: first-success times and approach heights differ between episodes.
    first = np.argmax(success, 1)[success.any(1)]
    assert first.std() > 2.0
    assert rollout["action"][:, 15, 2].std() > 0.01


def test_arm_tracks_pose_targets_in_simulation(rollout):
    """Where the expert holds a target (after its plan), the simulated TCP sits on it: IK + joint PD."""
    plan = rollout["plan_length"].astype(int)
    pos_err, rot_err = [], []
    for b in np.flatnonzero(plan + 3 <= N_STEPS):
        t = N_STEPS - 1  # observation at t results from the action at t - 1 (held since the plan ended)
        target = rollout["action"][b, t - 1]
        pos_err.append(np.linalg.norm(rollout["eef_pos"][b, t] - target[:3]))
        rot_err.append(
            np.degrees(
                float(
                    rotation.rotation_angle_between(
                        rotation.rot6d_to_matrix(jnp.asarray(rollout["eef_rot6d"][b, t])),
                        rotation.rot6d_to_matrix(jnp.asarray(target[3:9])),
                    )
                )
            )
        )
    assert len(pos_err) >= 32
    assert max(pos_err) < 3e-3, max(pos_err)  # holding the 0.1 kg cube
    assert max(rot_err) < 2.0, max(rot_err)


def test_demo_files_round_trip(rollout, tmp_path):
    episodes, n_failed = make_demos.episodes_from_rollout(rollout, post_success_steps=10)
    assert len(episodes) + n_failed == N_EPISODES
    buffer = make_demos.episodes_to_buffer(episodes)
    path = tmp_path / "lift.zarr"
    save_zarr_replay_buffer(path, buffer)
    loaded = load_zarr_replay_buffer(path)
    assert set(loaded.data) == set(make_demos.DATA_KEYS)
    np.testing.assert_array_equal(loaded.episode_ends, buffer.episode_ends)
    for k in make_demos.DATA_KEYS:
        np.testing.assert_array_equal(loaded.data[k], buffer.data[k])
    assert loaded.data["obs"].shape[1] == 20 and loaded.data["action"].shape[1] == 10
    # Each episode starts at a reset (gripper open, cube on the table) and ends with the cube lifted.
    for i in range(loaded.n_episodes):
        sl = loaded.episode_slice(i)
        cube_z = loaded.data["cube_pos"][sl, 2]
        assert cube_z[0] == pytest.approx(lift_model.CUBE_HALF, abs=1e-3)
        assert loaded.data["gripper_width"][sl][0, 0] == pytest.approx(0.08, abs=1e-3)
        assert cube_z[-1] > lift_model.CUBE_HALF + 0.04
    make_demos.write_summary(tmp_path / "lift.json", {"n_episodes": loaded.n_episodes})
    assert json.loads((tmp_path / "lift.json").read_text())["n_episodes"] == loaded.n_episodes


def test_make_demos_help():
    out = subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_demos.py"), "--help"],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "--n" in out.stdout and "--out" in out.stdout


@pytest.mark.slow
def test_make_demos_end_to_end(tmp_path):
    out = tmp_path / "lift.zarr"
    summary = make_demos.main(["--n=6", "--batch=8", "--n_steps=56", f"--out={out}"])
    loaded = load_zarr_replay_buffer(out)
    assert loaded.n_episodes == 6 == summary["n_episodes"]
    assert json.loads((tmp_path / "lift.json").read_text())["expert_success_rate"] >= 0.75
