"""Tests for envs/pusht_reference.py (gym-pusht adapted to Diffusion Policy's Push-T evaluation protocol)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gym_pusht  # noqa: F401

from envs.pusht_reference import (
    BLOCK_KEYPOINTS_LOCAL,
    PAPER_TEST_SEEDS,
    block_keypoints,
    evaluate_pusht,
    get_image_obs,
    get_keypoint_obs,
    get_state,
    keypoint_obs_from_state,
    make_env,
    reference_initial_state,
    reset_pose_after_reference_reset,
    reset_to_reference_state,
    set_exact_state,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"


@pytest.fixture(scope="module")
def human():
    if not DATA.exists():
        pytest.fail(f"human Push-T data not found at {DATA} (tests read ../shared/data beside the checkout)")
    import zarr

    root = zarr.open(str(DATA), mode="r")
    return {
        "root": root,
        "state": root["data/state"][:].astype(np.float64),
        "keypoint": root["data/keypoint"][:].astype(np.float64),
        "action": root["data/action"][:].astype(np.float64),
        "episode_ends": root["meta/episode_ends"][:],
    }


def _episode(human, ep):
    ends = human["episode_ends"]
    start = 0 if ep == 0 else int(ends[ep - 1])
    return start, int(ends[ep])


# ---------------------------------------------------------------------------------------------- initial states
def test_reference_initial_state_is_the_original_randomstate_draw():
    rs = np.random.RandomState(100000)
    expected = [
        rs.randint(50, 450),
        rs.randint(50, 450),
        rs.randint(100, 400),
        rs.randint(100, 400),
        rs.randn() * 2 * np.pi - np.pi,
    ]
    got = reference_initial_state(100000)
    assert got.shape == (5,) and got.dtype == np.float64
    np.testing.assert_array_equal(got, np.array(expected, dtype=np.float64))
    assert PAPER_TEST_SEEDS == tuple(range(100000, 100050))
    states = np.stack([reference_initial_state(s) for s in PAPER_TEST_SEEDS])
    assert np.all((states[:, :2] >= 50) & (states[:, :2] < 450))
    assert np.all((states[:, 2:4] >= 100) & (states[:, 2:4] < 400))
    assert np.all(states[:, :4] == np.round(states[:, :4]))
    assert len({tuple(s) for s in states}) == len(states)
    # angle = randn * 2pi - pi: centred on -pi with spread 2pi (not gym-pusht's uniform draw).
    assert -2.5 * np.pi < states[:, 4].mean() < 0.5 * np.pi and states[:, 4].std() > np.pi


def test_reset_to_state_sets_position_then_angle():
    env = make_env("keypoint")
    for seed in PAPER_TEST_SEEDS[:10]:
        state = reference_initial_state(seed)
        reset_to_reference_state(env, state, seed=seed)
        got = get_state(env)
        np.testing.assert_allclose(got[:2], state[:2], atol=1e-6)  # agent
        assert abs(got[4] - state[4]) < 1e-6  # block angle
        # gym-pusht (like the original test envs, legacy=True) sets the position before the angle, and the angle
        # rotates about the centre of gravity (0, 45): the body origin ends up moved.
        np.testing.assert_allclose(got[2:5], reset_pose_after_reference_reset(state), atol=1e-6)
        if abs(np.sin(state[4] / 2)) > 0.1:
            assert np.abs(got[2:4] - state[2:4]).max() > 1.0
        # The exact setter (angle before position) places a recorded pose itself, whatever the current pose.
        other = reference_initial_state(seed + 1000)
        set_exact_state(env, other)
        np.testing.assert_allclose(get_state(env), other, atol=1e-6)
    env.close()


# ---------------------------------------------------------------------------------------------- keypoints
def test_block_keypoints_reproduce_dataset(human):
    rows = np.sort(np.random.RandomState(0).choice(len(human["state"]), 2000, replace=False))
    state, kp = human["state"][rows], human["keypoint"][rows]
    pred = block_keypoints(state[:, 2:5])
    assert pred.shape == (2000, 9, 2)
    err = np.linalg.norm(pred - kp, axis=-1).max(-1)  # per frame, worst keypoint
    # Measured: median 1.6e-5 px, 75% 2.7e-4, 90% 7.8e-3, 99% 0.038, max 0.56 (frames in contact, where the
    # recorded keypoints were taken at a slightly different pose than data/state).
    assert np.median(err) < 1e-4
    assert np.percentile(err, 75) < 1e-3
    assert np.percentile(err, 99) < 0.1
    assert err.max() < 2.5
    # Every recorded keypoint set is a rigid motion of the constants (measured worst 2.4e-5 px).
    X = BLOCK_KEYPOINTS_LOCAL - BLOCK_KEYPOINTS_LOCAL.mean(0)
    for k in kp:
        Y = k - k.mean(0)
        U, _, Vt = np.linalg.svd(X.T @ Y)
        R = (U @ Vt).T
        assert np.linalg.det(R) > 0
        assert np.linalg.norm(X @ R.T - Y, axis=-1).max() < 1e-3
    # Batched shapes and the 20-dim observation layout (keypoints x0, y0, ..., then agent x, y).
    assert block_keypoints(state[:6, 2:5].reshape(2, 3, 3)).shape == (2, 3, 9, 2)
    obs = keypoint_obs_from_state(state[:5])
    assert obs.shape == (5, 20) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:, :18], pred[:5].reshape(5, 18), atol=1e-3)
    np.testing.assert_array_equal(obs[:, 18:], state[:5, :2].astype(np.float32))


# ---------------------------------------------------------------------------------------------- images
def test_rendered_image_matches_dataset(human):
    img = human["root"]["data/img"]
    rows = np.sort(np.random.RandomState(1).choice(len(human["state"]), 20, replace=False))
    env = make_env("image")
    env.reset(seed=0)
    maes = []
    for i in rows:
        set_exact_state(env, human["state"][i])
        rendered, agent_pos = get_image_obs(env)
        assert rendered.shape == (96, 96, 3) and rendered.dtype == np.uint8
        np.testing.assert_allclose(agent_pos, human["state"][i, :2], atol=1e-4)
        maes.append(np.abs(rendered.astype(np.float32) - img[i].astype(np.float32)).mean())
    env.close()
    # Measured: mean 0.061 / 255, worst frame 0.114 / 255 (a few edge pixels of the goal and the T differ).
    assert np.mean(maes) < 0.15
    assert np.max(maes) < 0.3


# ---------------------------------------------------------------------------------------------- evaluation
def _coverage_reward(state, exact):
    env = make_env("keypoint")
    reset_to_reference_state(env, state)
    if exact:
        set_exact_state(env, state)
    cov = env._get_coverage()
    env.close()
    return float(np.clip(cov / 0.95, 0, 1))


def test_evaluate_hold_policy_keypoint():
    seeds = list(PAPER_TEST_SEEDS[:3])
    calls = []

    def hold(obs):  # always target the agent's current position: nothing moves
        assert set(obs) == {"obs"}
        o = obs["obs"]
        assert o.shape == (3, 2, 20) and o.dtype == np.float32
        calls.append(o.copy())
        return np.repeat(o[:, -1:, 18:20], 16, axis=1)

    res = evaluate_pusht(hold, seeds, "keypoint", max_steps=20, progress=False)
    assert len(calls) == 3  # ceil(20 / 8) chunks
    # At reset the first observation is repeated To times; it is the keypoint obs of the reset pose.
    np.testing.assert_array_equal(calls[0][:, 0], calls[0][:, 1])
    for j, s in enumerate(seeds):
        st = reference_initial_state(s)
        exp = keypoint_obs_from_state(np.concatenate([st[:2], reset_pose_after_reference_reset(st)]))
        np.testing.assert_allclose(calls[0][j, -1], exp, atol=1e-3)
    assert res["n_episodes"] == 3 and res["seeds"] == seeds
    for key in ("episode_max_reward", "episode_success", "episode_steps"):
        assert len(res[key]) == 3
    assert res["episode_steps"] == [20, 20, 20]
    assert res["episode_success"] == [False] * 3 and res["success_rate"] == 0.0
    expected = [_coverage_reward(reference_initial_state(s), exact=False) for s in seeds]
    np.testing.assert_allclose(res["episode_max_reward"], expected, atol=1e-3)
    assert 0.0 <= res["mean_score"] <= 1.0
    assert res["mean_score"] == pytest.approx(np.mean(res["episode_max_reward"]))


def test_evaluate_image_obs_and_video(tmp_path):
    seeds = [100000, 100001]
    rng = np.random.RandomState(0)
    first = {}

    def random_policy(obs):
        assert set(obs) == {"image", "agent_pos"}
        n = obs["image"].shape[0]
        assert obs["image"].shape == (n, 3, 96, 96, 3) and obs["image"].dtype == np.uint8
        assert obs["agent_pos"].shape == (n, 3, 2) and obs["agent_pos"].dtype == np.float32
        first.setdefault("obs", {k: v.copy() for k, v in obs.items()})
        return rng.uniform(60, 450, size=(n, 4, 2))

    video = tmp_path / "sub" / "eval.mp4"
    res = evaluate_pusht(
        random_policy,
        seeds,
        "image",
        n_obs_steps=3,
        n_action_steps=4,
        max_steps=10,
        video_path=video,
        video_episodes=4,
        progress=True,
        video_size=128,
    )
    assert res["episode_steps"] == [10, 10]
    assert all(0.0 <= r <= 1.0 for r in res["episode_max_reward"])
    # First call: the reset image repeated, equal to a fresh render of the reset state.
    env = make_env("image")
    reset_to_reference_state(env, reference_initial_state(seeds[0]))
    img0, pos0 = get_image_obs(env)
    env.close()
    for t in range(3):
        np.testing.assert_array_equal(first["obs"]["image"][0, t], img0)
        np.testing.assert_allclose(first["obs"]["agent_pos"][0, t], pos0, atol=1e-4)
    # Video: 2 episodes tiled side by side, reset frame + one per env step, no temp file left behind.
    assert video.exists() and sorted(p.name for p in video.parent.iterdir()) == ["eval.mp4"]
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(video))
    frames = [f for f in reader]
    meta = reader.get_meta_data()
    reader.close()
    assert len(frames) == 11
    assert frames[0].shape == (128, 256, 3)
    assert meta["fps"] == pytest.approx(10.0)


def test_evaluate_failure_leaves_no_video_and_bad_actions_raise(tmp_path):
    video = tmp_path / "v.mp4"
    n_calls = []

    def crashing(obs):
        n_calls.append(1)
        if len(n_calls) > 1:
            raise RuntimeError("boom")
        return np.repeat(obs["obs"][:, -1:, 18:20], 8, axis=1)

    with pytest.raises(RuntimeError, match="boom"):
        evaluate_pusht(crashing, [100000], "keypoint", max_steps=20, video_path=video, progress=False)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError):
        evaluate_pusht(lambda obs: np.zeros((1, 4, 2)), [100000], "keypoint", max_steps=8, progress=False)


def test_replay_human_episode_reaches_recorded_success(human):
    ep = 160  # 147 steps; the last recorded action brings coverage above 0.95
    start, end = _episode(human, ep)
    states, actions = human["state"][start:end], human["action"][start:end]
    data_obs = np.concatenate([human["keypoint"][start:end].reshape(-1, 18), states[:, :2]], axis=1)
    Ta = 8
    obs_err = []

    def replay(obs):
        k = len(obs_err)
        obs_err.append(np.abs(obs["obs"][0, -1] - data_obs[k * Ta]).max())
        chunk = actions[k * Ta : (k + 1) * Ta]
        chunk = np.concatenate([chunk, np.repeat(actions[-1:], Ta - len(chunk), 0)])
        return chunk[None]

    res = evaluate_pusht(
        replay,
        [ep],
        "keypoint",
        max_steps=end - start,
        progress=False,
        initial_states=[states[0]],
        exact_reset=True,
    )
    # The observations seen by the policy match the dataset's (measured worst 0.026 px).
    assert max(obs_err) < 0.1
    env = make_env("keypoint")
    env.reset(seed=0)
    recorded_cov = []
    for s in states:
        set_exact_state(env, s)
        recorded_cov.append(env._get_coverage())
    env.close()
    recorded_best = float(np.clip(max(recorded_cov) / 0.95, 0, 1))
    assert recorded_best < 1.0  # the recorded states themselves stay below 0.95 coverage ...
    assert res["episode_success"] == [True]  # ... the final recorded action reaches success, on the last step
    assert res["episode_steps"] == [end - start]
    assert res["episode_max_reward"] == [1.0] and res["mean_score"] == 1.0


def test_get_keypoint_obs_matches_state():
    env = make_env("keypoint")
    state = np.array([100.0, 200.0, 250.0, 260.0, 0.7])
    reset_to_reference_state(env, state)
    set_exact_state(env, state)
    np.testing.assert_allclose(get_keypoint_obs(env), keypoint_obs_from_state(state), atol=1e-4)
    env.close()
