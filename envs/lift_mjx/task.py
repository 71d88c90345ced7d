"""MJX Lift as a Diffusion Policy task: demonstrations on first use, the replay buffer, evaluation rollouts.

* :func:`ensure_demos` - the scripted-expert demos zarr at a path, generated (``tools/make_demos.py``) if missing;
* :func:`load_lift` - the replay buffer the training loop reads: ``obs`` (N, 20) and ``action`` (N, 10) float32;
* :func:`lift_env_for_rollout` / :func:`initial_states` - the environment and the evaluation's initial conditions
  for :func:`dp_jax.rollout.rollout`.

Observations and actions are raw (metres, rot6d, gripper command in [-1, 1]); the policy normalizes them.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import io
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import dp_jax
from dp_jax.data.replay_buffer import DatasetError, ReplayBuffer, load_zarr_replay_buffer
from envs.lift_mjx.env import ACTION_DIM, OBS_DIM, LiftEnv, LiftState
from envs.lift_mjx.render import make_renderer

_MAKE_DEMOS = Path(__file__).resolve().parents[2] / "tools" / "make_demos.py"


def summary_path(path: str | os.PathLike) -> Path:
    """The JSON summary ``tools/make_demos.py`` writes beside ``<name>.zarr``: ``<name>.json``."""
    path = Path(path)
    return path.with_name(path.name.removesuffix(".zarr") + ".json")


def _existing_episodes(path: Path) -> int:
    """Episodes recorded in the summary of a complete demos zarr at ``path``; 0 if either is missing or unreadable.

    The zarr is renamed into place before the summary is written, so a summary means a complete dataset.
    """
    try:
        summary = json.loads(summary_path(path).read_text())
    except (OSError, ValueError):
        return 0
    if not (path / "meta" / "episode_ends").exists():
        return 0
    return int(summary.get("n_episodes", 0))


@functools.cache
def _make_demos_module():
    """``tools/make_demos.py`` (a script, not a package module) imported from the checkout."""
    if not _MAKE_DEMOS.exists():
        raise DatasetError(
            f"cannot generate Lift demos: {_MAKE_DEMOS} not found (run from a dp_jax checkout, or make them "
            "elsewhere with tools/make_demos.py and pass --config.dataset.path)"
        )
    spec = importlib.util.spec_from_file_location("make_demos", _MAKE_DEMOS)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ensure_demos(path: str | os.PathLike, n_demos: int, seed: int = 0) -> Path:
    """The scripted-expert demos zarr at ``path``, generated first unless it already holds >= ``n_demos`` episodes.

    Generation runs ``tools/make_demos.py`` (batched expert, failures left out, zarr + ``<name>.json`` summary
    written atomically) with a progress bar on stderr, and prints one line: expert success rate and output path.
    An existing dataset with fewer episodes (or without its summary: an interrupted run) is replaced.

    Raises:
      DatasetError: generation produced no successful episode, or fewer than ``n_demos``.
    """
    path = Path(path)
    if _existing_episodes(path) >= n_demos:
        return path
    make_demos = _make_demos_module()
    # Batches of up to 128 episodes: with the expert at ~100% one batch usually suffices.
    argv = [f"--n={n_demos}", f"--out={path}", f"--seed={seed}", f"--batch={min(128, n_demos)}", "--overwrite"]
    stdout = io.StringIO()
    try:
        with contextlib.redirect_stdout(stdout):  # the tool prints two lines; we print one (tqdm is on stderr)
            summary = make_demos.main(argv)
    except SystemExit as err:  # the tool exits when nothing succeeded
        raise DatasetError(f"Lift demo generation failed: {err}") from None
    if summary["n_episodes"] < n_demos:
        raise DatasetError(
            f"{path}: the expert succeeded in only {summary['n_episodes']} of {summary['episodes_simulated']} "
            f"episodes (< {n_demos} demos asked for)"
        )
    print(
        f"lift_mjx demos: expert success rate {summary['expert_success_rate']:.1%} over "
        f"{summary['episodes_simulated']} episodes; wrote {summary['n_episodes']} demos "
        f"({summary['n_steps']} steps) to {path} in {summary['seconds']:.0f} s",
        flush=True,
    )
    return path


def load_lift(path: str | os.PathLike, n_episodes: int | None = None) -> ReplayBuffer:
    """The Lift demos as the policy's replay buffer: ``obs`` (N, OBS_DIM) and ``action`` (N, 10), float32.

    ``n_episodes``: keep only the first so many episodes (default: all), so ``dataset.n_demos`` means the demos
    trained on even when the file at the path holds more.

    ``obs`` concatenates :data:`envs.lift_mjx.OBS_KEYS` (eef_pos, eef_rot6d, gripper_width, cube_pos, cube_quat,
    eef_to_cube); ``action`` is the absolute TCP pose target (pos 3 + rot6d 6) and the gripper command (1).
    """
    raw = load_zarr_replay_buffer(path, keys=["obs", "action"])
    obs, action = raw.data["obs"], raw.data["action"]
    if obs.shape[1:] != (OBS_DIM,) or action.shape[1:] != (ACTION_DIM,):
        raise DatasetError(
            f"{path}: expected obs (N, {OBS_DIM}) and action (N, {ACTION_DIM}), "
            f"got {obs.shape} and {action.shape} (demos from another Lift version? delete and regenerate)"
        )
    ends = raw.episode_ends
    if n_episodes is not None:
        if not 0 < n_episodes <= len(ends):
            raise DatasetError(f"{path}: asked for {n_episodes} episodes, it holds {len(ends)}")
        ends = ends[:n_episodes]
        obs, action = obs[: ends[-1]], action[: ends[-1]]
    data = {"obs": obs.astype(np.float32), "action": action.astype(np.float32)}
    return ReplayBuffer(data=data, episode_ends=ends)


@functools.cache
def default_env() -> LiftEnv:
    """One shared :class:`LiftEnv` with the default config (model loading is not free)."""
    return LiftEnv()


def lift_env_for_rollout(env: LiftEnv | None = None):
    """``env`` (default: :func:`default_env`) as a :class:`dp_jax.rollout.BatchedEnv` of single-env functions.

    observe -> ``{"obs": (OBS_DIM,)}`` raw; reward -> (success as float32 (), success bool ()), so the per-episode
    max reward is 1 for an episode that lifted the cube at some step and the mean score equals the success rate;
    render -> (120, 160, 3) uint8 frame (:mod:`envs.lift_mjx.render`, no OpenGL needed).
    """
    from dp_jax.rollout import BatchedEnv

    env = default_env() if env is None else env

    def observe(state: LiftState) -> dict:
        return {"obs": env.observe(state)["obs"]}

    def reward(state: LiftState):
        success = env.success(state)
        return success.astype(jnp.float32), success

    draw = make_renderer(env.mj_model)

    def render(state: LiftState) -> jax.Array:
        return draw(state.data)

    return BatchedEnv(step=env.step, observe=observe, reward=reward, render=render)


def initial_states(seed: int, n: int, env: LiftEnv | None = None) -> LiftState:
    """``n`` evaluation initial states (batched on axis 0): episode i is ``env.reset(PRNGKey(seed + i))``.

    As Push-T's test seeds: episode i depends only on ``seed + i``, so 50 episodes are the first 50 of 500. The
    demos reset from keys split off ``fold_in(PRNGKey(dataset.seed), batch)``, never a bare ``PRNGKey(s)``, so
    test initial conditions (``eval.first_seed`` = 100000..) are not training ones.
    """
    env = default_env() if env is None else env
    seeds = jnp.asarray(seed, jnp.uint32) + jnp.arange(n, dtype=jnp.uint32)
    return _seeded_resets(env)(seeds)


@functools.cache
def _seeded_resets(env: LiftEnv):
    """jit(vmap(reset from a seed)) per env, so repeated calls with the same n reuse one compilation."""
    return dp_jax.sim_jit(jax.vmap(lambda s: env.reset(jax.random.PRNGKey(s))))


__all__ = ["default_env", "ensure_demos", "initial_states", "lift_env_for_rollout", "load_lift", "summary_path"]
