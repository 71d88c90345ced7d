"""MJX Lift: a Panda-like 7-DoF arm lifts a 0.05 m cube off a table (robomimic Lift, rebuilt for MJX).

* :mod:`envs.lift_mjx.model` - the MJCF (Franka's DH kinematics, datasheet joint limits and masses, capsule
  visuals, box finger pads, a table plane and a free cube) and its constants.
* :mod:`envs.lift_mjx.env` - :class:`LiftEnv`: pure ``reset(key)``, ``step(state, action)``, ``observe(state)``,
  ``success(state)``; 10-dim absolute end-effector pose actions (pos3 + rot6d + gripper), DLS IK in JAX.
* :mod:`envs.lift_mjx.expert` - the scripted, randomised expert and its batched ``lax.scan`` rollout.

Jit its functions with :func:`dp_jax.sim_jit`: on the CPU, MJX forward kinematics of the 7-link chain is
exponentially slow under XLA's default options.
"""

from envs.lift_mjx.env import (
    ACTION_DIM,
    OBS_DIM,
    OBS_KEYS,
    LiftConfig,
    LiftEnv,
    LiftState,
    forward_kinematics,
    solve_ik,
)
from envs.lift_mjx.expert import make_rollout, run_expert

__all__ = [
    "ACTION_DIM",
    "OBS_DIM",
    "OBS_KEYS",
    "LiftConfig",
    "LiftEnv",
    "LiftState",
    "forward_kinematics",
    "make_rollout",
    "run_expert",
    "solve_ik",
]
