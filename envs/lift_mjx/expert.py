"""Scripted Lift expert with the privileged cube pose, batched with vmap and rolled out with ``lax.scan``.

Plan per episode (durations in control steps, all drawn per episode from its key so demos vary):

1. approach: from the start TCP pose to a pre-grasp pose ``approach_height`` above the grasp point, along a
   quadratic Bezier curve through a randomly displaced mid-point, with a minimum-jerk time profile; the
   orientation slerps to "pointing down, yaw aligned with the cube" (cube yaw taken mod 90 degrees, choosing
   the representative nearest the start yaw, so the wrist turns at most 45 degrees);
2. pause (0..``max_pause`` steps), then descend straight down to the grasp point (cube centre plus a small
   random offset);
3. close the gripper and hold still for a few steps;
4. lift straight up to ``lift_height`` (TCP z, metres) and hold.

Until the gripper closes, the grasp point follows the cube's observed pose (closed loop); from then on it is
frozen. Gripper command: -1 (open) until the close phase, then +1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

import dp_jax
from dp_jax import rotation
from envs.lift_mjx.env import LiftEnv

_DOWN = jnp.diag(jnp.array([1.0, -1.0, -1.0]))  # TCP pointing down, hand x along world x (the home pose)


@struct.dataclass
class ExpertParams:
    """Per-episode randomisation (all scalars; durations in control steps)."""

    t_approach: jax.Array
    t_pause: jax.Array
    t_descend: jax.Array
    t_close: jax.Array
    t_lift: jax.Array
    approach_height: jax.Array  # m above the grasp point
    lift_height: jax.Array  # m, TCP z at the end
    grasp_offset: jax.Array  # (3,) m, added to the cube centre
    mid_offset: jax.Array  # (3,) m, displacement of the approach curve's mid-point


@struct.dataclass
class ExpertCarry:
    start_pos: jax.Array  # (3,) TCP position at t = 0
    start_rot: jax.Array  # (3, 3)
    grasp_pos: jax.Array  # (3,) last grasp point (frozen once the gripper closes)
    grasp_yaw: jax.Array  # ()


def sample_params(key) -> ExpertParams:
    ks = jax.random.split(key, 9)
    u = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, minval=lo, maxval=hi)
    ri = lambda k, lo, hi: jax.random.randint(k, (), lo, hi + 1).astype(jnp.float32)
    return ExpertParams(
        t_approach=ri(ks[0], 12, 20),
        t_pause=ri(ks[1], 0, 4),
        t_descend=ri(ks[2], 6, 12),
        t_close=ri(ks[3], 3, 6),
        t_lift=ri(ks[4], 8, 14),
        approach_height=u(ks[5], 0.06, 0.14),
        lift_height=u(ks[6], 0.14, 0.22),
        grasp_offset=u(ks[7], jnp.array([-0.004, -0.004, -0.006]), jnp.array([0.004, 0.004, 0.004]), (3,)),
        mid_offset=u(ks[8], jnp.array([-0.05, -0.05, 0.0]), jnp.array([0.05, 0.05, 0.08]), (3,)),
    )


def plan_length(params: ExpertParams):
    """Control steps until the lift ends (the expert holds still afterwards)."""
    return params.t_approach + params.t_pause + params.t_descend + params.t_close + params.t_lift


def _min_jerk(u):
    u = jnp.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u**2)


def _aligned_yaw(cube_quat, start_yaw):
    """Cube yaw mod 90 degrees, the representative nearest ``start_yaw``."""
    yaw = rotation.quat_to_yaw(cube_quat)
    quarter = jnp.pi / 2
    return start_yaw + jnp.mod(yaw - start_yaw + quarter / 2, quarter) - quarter / 2


def init_carry(obs: dict) -> ExpertCarry:
    start_rot = rotation.rot6d_to_matrix(obs["eef_rot6d"])
    start_yaw = jnp.arctan2(start_rot[1, 0], start_rot[0, 0])
    return ExpertCarry(
        start_pos=obs["eef_pos"],
        start_rot=start_rot,
        grasp_pos=obs["cube_pos"],
        grasp_yaw=_aligned_yaw(obs["cube_quat"], start_yaw),
    )


def expert_action(params: ExpertParams, carry: ExpertCarry, obs: dict, t):
    """One episode's (10,) action at control step ``t`` and the updated carry."""
    t = jnp.asarray(t, jnp.float32)
    t1 = params.t_approach
    t2 = t1 + params.t_pause
    t3 = t2 + params.t_descend
    t4 = t3 + params.t_close

    start_yaw = jnp.arctan2(carry.start_rot[1, 0], carry.start_rot[0, 0])
    tracking = t < t3  # the grasp point follows the cube until the gripper closes
    grasp_pos = jnp.where(tracking, obs["cube_pos"] + params.grasp_offset, carry.grasp_pos)
    grasp_yaw = jnp.where(tracking, _aligned_yaw(obs["cube_quat"], start_yaw), carry.grasp_yaw)
    carry = carry.replace(grasp_pos=grasp_pos, grasp_yaw=grasp_yaw)

    pre = grasp_pos + jnp.array([0.0, 0.0, 1.0]) * params.approach_height
    # Approach: quadratic Bezier start -> mid -> pre-grasp.
    s = _min_jerk((t + 1.0) / t1)  # the action at step t is where the TCP should be one step later
    mid = 0.5 * (carry.start_pos + pre) + params.mid_offset
    approach = (1 - s) ** 2 * carry.start_pos + 2 * (1 - s) * s * mid + s**2 * pre
    descend = pre + (grasp_pos - pre) * _min_jerk((t + 1.0 - t2) / params.t_descend)
    lift_z = grasp_pos[2] + (params.lift_height - grasp_pos[2]) * _min_jerk((t + 1.0 - t4) / params.t_lift)
    lift = jnp.concatenate([grasp_pos[:2], lift_z[None]])
    pos = jnp.where(t < t1, approach, jnp.where(t < t2, pre, jnp.where(t < t3, descend, grasp_pos)))
    pos = jnp.where(t < t4, pos, lift)

    # Orientation: slerp from the start rotation to the grasp rotation during the approach.
    goal_rot = rotation.rotation_about_z(grasp_yaw) @ _DOWN
    rel = rotation.matrix_to_axis_angle(carry.start_rot.T @ goal_rot)
    rot = carry.start_rot @ rotation.axis_angle_to_matrix(rel * s)
    gripper = jnp.where(t < t3, -1.0, 1.0)
    action = jnp.concatenate([pos, rotation.matrix_to_rot6d(rot), gripper[None]])
    return action, carry


def make_rollout(env: LiftEnv, n_steps: int):
    """A jitted ``rollout(keys (B, 2)) -> dict`` running the expert in B environments for ``n_steps`` steps.

    Returns arrays with leading (B, n_steps): every observation key of ``env.observe`` (the observation
    *before* each action), ``action`` (10), ``qpos`` (physics state before each action), ``success`` (bool,
    after the action), and ``plan_length`` (B,) the expert's scripted duration.
    """

    def one_episode(key):
        k_reset, k_params = jax.random.split(key)
        state = env.reset(k_reset)
        params = sample_params(k_params)
        carry = init_carry(env.observe(state))

        def body(c, t):
            state, carry = c
            obs = env.observe(state)
            action, carry = expert_action(params, carry, obs, t)
            qpos = state.data.qpos
            state = env.step(state, action)
            return (state, carry), {**obs, "action": action, "qpos": qpos, "success": env.success(state)}

        _, traj = jax.lax.scan(body, (state, carry), jnp.arange(n_steps))
        return traj, plan_length(params)

    @dp_jax.sim_jit
    def rollout(keys):
        traj, lengths = jax.vmap(one_episode)(keys)
        return {**traj, "plan_length": lengths}

    return rollout


def run_expert(key, n_episodes: int, env: LiftEnv | None = None, n_steps: int = 70) -> dict:
    """Roll out ``n_episodes`` expert episodes in one batch (see :func:`make_rollout` for the result)."""
    env = LiftEnv() if env is None else env
    return make_rollout(env, n_steps)(jax.random.split(key, n_episodes))


__all__ = ["ExpertParams", "expert_action", "init_carry", "make_rollout", "run_expert", "sample_params"]
