"""Push-T in MJX as a `dp_jax.rollout.BatchedEnv`: observations, reward and frames of one environment."""

from __future__ import annotations

import jax.numpy as jnp

from dp_jax.rollout import BatchedEnv
from envs.pusht_mjx import physics
from envs.pusht_mjx.coverage import coverage, reward, success
from envs.pusht_mjx.render import render_pusht
from envs.pusht_reference import BLOCK_KEYPOINTS_LOCAL


def keypoint_obs(state5: jnp.ndarray) -> jnp.ndarray:
    """(5,) state -> (20,) the dataset's low-dim observation: 9 block keypoints (x0, y0, x1, ...) then agent xy."""
    c, s = jnp.cos(state5[4]), jnp.sin(state5[4])
    rot = jnp.array([[c, -s], [s, c]])
    keypoints = jnp.asarray(BLOCK_KEYPOINTS_LOCAL, jnp.float32) @ rot.T + state5[2:4]
    return jnp.concatenate([keypoints.reshape(18), state5[:2]]).astype(jnp.float32)


def pusht_env(obs_type: str, video_size: int = 192) -> BatchedEnv:
    """obs_type "keypoint": {"obs": (20,)}; "image": {"image": (96, 96, 3) uint8, "agent_pos": (2,)}."""
    if obs_type not in ("keypoint", "image"):
        raise ValueError(f"obs_type must be 'keypoint' or 'image', got {obs_type!r}")

    def observe(state):
        s5 = physics.get_state5(state)
        if obs_type == "keypoint":
            return {"obs": keypoint_obs(s5)}
        return {"image": render_pusht(s5[:2], s5[2:5]), "agent_pos": s5[:2].astype(jnp.float32)}

    def reward_and_success(state):
        cov = coverage(physics.get_state5(state)[2:5])
        return reward(cov).astype(jnp.float32), success(cov)

    def render(state):
        s5 = physics.get_state5(state)
        return render_pusht(s5[:2], s5[2:5], size=video_size)

    return BatchedEnv(step=physics.step, observe=observe, reward=reward_and_success, render=render)
