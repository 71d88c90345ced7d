"""Push-T evaluation on the community simulator (gym-pusht), following Diffusion Policy's protocol.

gym-pusht (PyPI, pymunk physics) has the same task, physics and renderer as the original Diffusion Policy
``PushTEnv``; this module adapts it to the paper's evaluation protocol:

* the original env's seeded reset draw (:func:`reference_initial_state`), passed to gym-pusht through
  ``env.reset(options={"reset_to_state": state})``, which, like the original test envs (``legacy=True``),
  sets the block's position *before* its angle and then runs one 0.01 s physics step;
* the dataset's 20-dim keypoint observation (9 block keypoints fixed in the block frame + agent position),
  which gym-pusht does not provide (its ``environment_state`` holds the 8 polygon vertices instead);
* the 96x96 image observation (gym-pusht's own observation render, identical to the dataset's renderer);
* lock-step batched rollouts with observation stacking (To) and action chunks (Ta), like the reference
  ``MultiStepWrapper``, scored as the mean over episodes of the per-episode max reward (``mean_score``).

Facts about gym-pusht 0.1.8 this relies on (read from its source):
* ``PushTEnv(obs_type, render_mode="rgb_array", observation_width=96, observation_height=96,
  visualization_width=680, visualization_height=680)``; obs_type in {"state", "environment_state_agent_pos",
  "pixels", "pixels_agent_pos"}. ``"pixels_agent_pos"`` gives ``{"pixels": (96,96,3) uint8,
  "agent_pos": (2,) float64}``; ``env.render()`` gives the larger visualization frame (with a red cross at the
  last action).
* ``step`` returns ``reward = clip(coverage / 0.95, 0, 1)``, ``terminated = info["is_success"] = coverage > 0.95``,
  ``info["coverage"]``, and never truncates (the 300-step limit comes only from ``gym.make``'s TimeLimit; we
  build ``PushTEnv`` directly and count steps ourselves).
* ``reset`` rebuilds the pymunk space; ``reset_to_state`` is ``[agent_x, agent_y, block_x, block_y, angle]``.

This module must not import dp_jax: the policy is any callable.
"""

from __future__ import annotations

import os
import tempfile
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame draws on off-screen surfaces only

__all__ = [
    "BLOCK_COG_LOCAL",
    "BLOCK_KEYPOINTS_LOCAL",
    "PAPER_TEST_SEEDS",
    "block_keypoints",
    "evaluate_pusht",
    "get_image_obs",
    "get_keypoint_obs",
    "get_state",
    "keypoint_obs_from_state",
    "make_env",
    "reference_initial_state",
    "reset_pose_after_reference_reset",
    "reset_to_reference_state",
    "set_exact_state",
    "write_video",
]

# The paper's 50 test initial conditions (the runner's test_start_seed 100000, n_test 50).
PAPER_TEST_SEEDS: tuple[int, ...] = tuple(range(100000, 100050))

# The 9 keypoints of the dataset (data/keypoint) in the T block's body frame (pymunk body coordinates, pixels;
# the bar spans x -60..60, y 0..30 and the stem x -15..15, y 30..120). The original env samples them once on
# the block's shape, so they are not round numbers. Recovered from pusht_cchi_v7_replay.zarr by least squares
# (world = R(angle) @ local + (x, y)) over the 13,755 frames with n_contacts == 0: per-point std 1.5e-4 px.
# Every recorded keypoint set is a rigid copy of these constants to 2e-5 px (Procrustes fit per frame); on the
# median frame they match the recorded state's pose to 6e-5 px. In ~10% of the frames (nearly all with contacts)
# the recorded keypoints come from a slightly different block pose than data/state (up to ~0.04 px / 5e-4 rad
# in typical cases, 2.15 px at worst), a property of the recording, not of these constants.
BLOCK_KEYPOINTS_LOCAL: np.ndarray = np.array(
    [
        [9.269787, 90.040974],
        [-60.983473, -1.186729],
        [60.912755, -1.393365],
        [-0.270504, 25.543625],
        [-14.064927, 122.815854],
        [39.002738, 32.857404],
        [-39.966415, 32.729656],
        [-16.824344, 62.863179],
        [23.541460, -1.700288],
    ],
    dtype=np.float64,
)
BLOCK_KEYPOINTS_LOCAL.setflags(write=False)

# The block's centre of gravity in its body frame (mean of the bar's and stem's centroids), as gym-pusht and the
# original env set it; rotation happens about this point.
BLOCK_COG_LOCAL: np.ndarray = np.array([0.0, 45.0])
BLOCK_COG_LOCAL.setflags(write=False)


# --------------------------------------------------------------------------------------------------------------
# Initial states and poses
# --------------------------------------------------------------------------------------------------------------
def reference_initial_state(seed: int) -> np.ndarray:
    """The original Diffusion Policy PushTEnv's seeded reset draw: (5,) float64
    [agent_x, agent_y, block_x, block_y, block_angle], agent in [50,450), block in [100,400), angle ~ N(-pi, 2pi)."""
    rs = np.random.RandomState(seed)
    state = np.array(
        [
            rs.randint(50, 450),
            rs.randint(50, 450),
            rs.randint(100, 400),
            rs.randint(100, 400),
            rs.randn() * 2 * np.pi - np.pi,
        ],
        dtype=np.float64,
    )
    return state


def _rot(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (..., 2, 2)


def reset_pose_after_reference_reset(state: np.ndarray) -> np.ndarray:
    """Block pose (x, y, angle) that ``reset_to_state`` (position set, then angle) produces, absent contacts.

    The fresh block has angle 0, so setting the position puts the centre of gravity at pos + cog; setting the
    angle then rotates about the centre of gravity, moving the body origin to pos + cog - R(angle) cog.
    The original env's test resets (legacy=True) do the same."""
    state = np.asarray(state, dtype=np.float64)
    pos = state[..., 2:4] + BLOCK_COG_LOCAL - (_rot(state[..., 4]) @ BLOCK_COG_LOCAL)
    return np.concatenate([pos, state[..., 4:5]], axis=-1)


def block_keypoints(block_pose: np.ndarray) -> np.ndarray:
    """(..., 3) block pose (x, y, angle) -> (..., 9, 2) keypoints in pixels, as pymunk's body.local_to_world."""
    block_pose = np.asarray(block_pose, dtype=np.float64)
    R = _rot(block_pose[..., 2])  # (..., 2, 2)
    return np.einsum("...ij,kj->...ki", R, BLOCK_KEYPOINTS_LOCAL) + block_pose[..., None, :2]


def keypoint_obs_from_state(state: np.ndarray) -> np.ndarray:
    """(..., 5) state -> (..., 20) float32 = concat(9 keypoints flattened (x0, y0, x1, ...), agent_x, agent_y),
    the dataset's low-dim observation."""
    state = np.asarray(state, dtype=np.float64)
    kp = block_keypoints(state[..., 2:5]).reshape(state.shape[:-1] + (18,))
    return np.concatenate([kp, state[..., :2]], axis=-1).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------
# Environment helpers
# --------------------------------------------------------------------------------------------------------------
def make_env(obs_type: str = "keypoint", video_size: int = 680):
    """A bare gym-pusht ``PushTEnv`` (no gym.make wrappers, no TimeLimit).

    obs_type "keypoint" builds the env with gym-pusht's cheap "state" observation (we compute keypoints
    ourselves); "image" builds it with "pixels_agent_pos" (96x96 render each step)."""
    from gym_pusht.envs.pusht import PushTEnv

    if obs_type not in ("keypoint", "image"):
        raise ValueError(f"obs_type must be 'keypoint' or 'image', got {obs_type!r}")
    return PushTEnv(
        obs_type="state" if obs_type == "keypoint" else "pixels_agent_pos",
        render_mode="rgb_array",
        observation_width=96,
        observation_height=96,
        visualization_width=video_size,
        visualization_height=video_size,
    )


def reset_to_reference_state(env, state: np.ndarray, seed: int | None = None):
    """gym-pusht's own reset to a state (position, then angle, then one physics step): the paper's test reset."""
    return env.reset(seed=seed, options={"reset_to_state": np.asarray(state, dtype=np.float64)})


def set_exact_state(env, state: np.ndarray) -> None:
    """Put the env exactly in a recorded state (e.g. from the human data): angle before position, zero
    velocities, no physics step. The env must have been reset once (so that its pymunk space exists)."""
    state = np.asarray(state, dtype=np.float64)
    env.agent.velocity = (0.0, 0.0)
    env.agent.position = (float(state[0]), float(state[1]))
    env.block.velocity = (0.0, 0.0)
    env.block.angular_velocity = 0.0
    env.block.angle = float(state[4])
    env.block.position = (float(state[2]), float(state[3]))
    # The debug drawer reads the shapes' cached world vertices, which only a space step or cache_bb refreshes.
    for body in (env.agent, env.block):
        for shape in body.shapes:
            shape.cache_bb()
    env._last_action = None
    env.n_contact_points = 0


def get_state(env) -> np.ndarray:
    """(5,) float64 [agent_x, agent_y, block_x, block_y, block_angle] (angle not wrapped)."""
    return np.array([*env.agent.position, *env.block.position, env.block.angle], dtype=np.float64)


def get_keypoint_obs(env) -> np.ndarray:
    """(20,) float32 keypoint observation of the env's current state."""
    return keypoint_obs_from_state(get_state(env))


def get_image_obs(env) -> tuple[np.ndarray, np.ndarray]:
    """((96, 96, 3) uint8 image, (2,) float32 agent position): gym-pusht's observation render (no action
    marker), which reproduces the dataset's data/img to a mean absolute error of ~0.06 / 255."""
    if env.obs_type == "pixels_agent_pos":
        return _image_obs_from_gym(env.get_obs())
    img = env._render(visualize=False)  # the render behind gym-pusht's "pixels" observation
    return np.ascontiguousarray(img, dtype=np.uint8), np.array(env.agent.position, dtype=np.float32)


def _image_obs_from_gym(obs: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(obs["pixels"], dtype=np.uint8), np.asarray(obs["agent_pos"], dtype=np.float32)


# --------------------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------------------
def write_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """Writes (H, W, 3) uint8 frames as an H.264 mp4, through a temporary file renamed when complete."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp.mp4", dir=path.parent)
    os.close(fd)
    try:
        writer = imageio.get_writer(
            tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p"
        )
        try:
            for frame in frames:
                writer.append_data(frame)
        finally:
            writer.close()
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def evaluate_pusht(
    policy_fn: Callable[[dict[str, np.ndarray]], np.ndarray],
    seeds: Sequence[int],
    obs_type: str,
    n_obs_steps: int = 2,
    n_action_steps: int = 8,
    max_steps: int = 300,
    video_path: str | os.PathLike | None = None,
    video_episodes: int = 4,
    progress: bool = True,
    *,
    initial_states: Sequence[np.ndarray] | None = None,
    exact_reset: bool = False,
    video_size: int = 256,
    video_fps: int = 10,
) -> dict:
    """Roll out ``policy_fn`` on one gym-pusht episode per seed, all envs in lock-step.

    Each env is reset with ``reset_to_state = reference_initial_state(seed)`` (or ``initial_states[i]`` if
    given; ``exact_reset=True`` then places that state exactly, angle before position, as for replaying human
    data). The policy is called once per chunk with the live envs batched:
    keypoint: ``{"obs": (n, To, 20) float32}``; image: ``{"image": (n, To, 96, 96, 3) uint8,
    "agent_pos": (n, To, 2) float32}``; it returns (n, >= n_action_steps, 2) absolute pixel targets, of which the
    first n_action_steps are executed. At reset the first observation is repeated To times. An episode ends on
    success (coverage > 0.95, gym-pusht terminates) or after max_steps env steps; the remaining actions of a
    chunk are not executed after it ends.

    Returns mean_score (mean of per-episode max step reward), success_rate, n_episodes, seeds,
    episode_max_reward, episode_success, episode_steps.
    """
    if obs_type not in ("keypoint", "image"):
        raise ValueError(f"obs_type must be 'keypoint' or 'image', got {obs_type!r}")
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    if n == 0:
        raise ValueError("no seeds")
    if initial_states is not None and len(initial_states) != n:
        raise ValueError("initial_states must have one state per seed")
    To, Ta = int(n_obs_steps), int(n_action_steps)
    n_video = min(int(video_episodes), n) if video_path is not None else 0

    envs = [make_env(obs_type, video_size=video_size) for _ in range(n)]

    def observe(env, gym_obs=None):
        if obs_type == "keypoint":
            return get_keypoint_obs(env)
        if gym_obs is not None:  # reuse the render gym-pusht just made in step()
            return _image_obs_from_gym(gym_obs)
        return get_image_obs(env)

    histories: list[deque] = []
    for i, env in enumerate(envs):
        state = reference_initial_state(seeds[i]) if initial_states is None else np.asarray(initial_states[i])
        reset_to_reference_state(env, state, seed=seeds[i])
        if exact_reset:
            set_exact_state(env, state)
        first = observe(env)
        histories.append(deque([first] * To, maxlen=To))

    max_reward = np.zeros(n, dtype=np.float64)
    success = np.zeros(n, dtype=bool)
    steps = np.zeros(n, dtype=np.int64)
    done = np.zeros(n, dtype=bool)

    frames: list[np.ndarray] = []
    last_render: list[np.ndarray | None] = [None] * n_video
    last_render_step = np.full(n_video, -1)

    def record_frame():
        # Finished episodes keep showing their last frame.
        for k in range(n_video):
            if last_render_step[k] != steps[k]:
                last_render[k] = envs[k].render()
                last_render_step[k] = steps[k]
        frames.append(np.concatenate(last_render, axis=1))

    if n_video:
        record_frame()

    pbar = None
    if progress:
        from tqdm.auto import tqdm

        pbar = tqdm(total=max_steps, desc=f"pusht eval ({obs_type}, {n} envs)", leave=False)

    global_step = 0
    try:
        while not done.all():
            live = np.flatnonzero(~done)
            if obs_type == "keypoint":
                obs = {"obs": np.stack([np.stack(histories[i]) for i in live]).astype(np.float32)}
            else:
                obs = {
                    "image": np.stack([np.stack([h[0] for h in histories[i]]) for i in live]).astype(np.uint8),
                    "agent_pos": np.stack([np.stack([h[1] for h in histories[i]]) for i in live]).astype(
                        np.float32
                    ),
                }
            actions = np.asarray(policy_fn(obs), dtype=np.float64)
            if (
                actions.ndim != 3
                or actions.shape[0] != len(live)
                or actions.shape[1] < Ta
                or actions.shape[2] != 2
            ):
                raise ValueError(f"policy_fn returned shape {actions.shape}, expected ({len(live)}, >= {Ta}, 2)")
            for t in range(Ta):
                any_live = False
                for j, i in enumerate(live):
                    if done[i]:
                        continue
                    any_live = True
                    gym_obs, reward, terminated, _, info = envs[i].step(actions[j, t])
                    steps[i] += 1
                    max_reward[i] = max(max_reward[i], float(reward))
                    success[i] |= bool(info["is_success"])
                    histories[i].append(observe(envs[i], gym_obs))
                    if terminated or steps[i] >= max_steps:
                        done[i] = True
                if not any_live:
                    break
                global_step += 1
                if pbar is not None:
                    pbar.update(1)
                    pbar.set_postfix(live=int((~done).sum()), score=f"{max_reward.mean():.3f}")
                if n_video and (global_step <= steps[:n_video].max()):
                    record_frame()
        if n_video:
            write_video(frames, Path(video_path), fps=video_fps)
    finally:
        if pbar is not None:
            pbar.close()
        for env in envs:
            env.close()

    return {
        "mean_score": float(max_reward.mean()),
        "success_rate": float(success.mean()),
        "n_episodes": n,
        "seeds": seeds,
        "episode_max_reward": [float(x) for x in max_reward],
        "episode_success": [bool(x) for x in success],
        "episode_steps": [int(x) for x in steps],
    }
