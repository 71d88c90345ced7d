"""Lift in MJX: pure-functional, jit/vmap-able reset/step/observe/success around the scene in ``model.py``.

Action (10,), robomimic's absolute end-effector pose convention (``control_delta=False``):

* ``[0:3]`` target tool-centre-point position, metres, world frame (table top z = 0, arm base at the origin);
* ``[3:9]`` target TCP orientation as rot6d = first two ROWS of the world-from-TCP rotation matrix
  (:mod:`dp_jax.rotation`; Gram-Schmidt makes any non-degenerate 6-vector valid);
* ``[9]`` gripper command in [-1, 1]: -1 fully open (0.08 m), +1 closed (finger targets 0, squeezing with up to
  ``FINGER_KP * 0.025`` = 10 N per finger on the 0.05 m cube); linear in between.

Each control step (``control_hz``, default 10 Hz) runs ``ik_iters`` damped-least-squares iterations from the
previous joint target toward the pose target (analytic forward kinematics of the same DH chain as the MJCF,
geometric Jacobian, null-space pull to the home posture, joint limits clamped), then ``n_substeps`` physics
steps (``model.TIMESTEP`` = 5 ms) during which the joint position targets ramp linearly from the previous to the
new solution (as a real robot interpolates 10 Hz commands). Joint PD + gravity compensation track them.

Success: the cube's centre is higher than ``table top + CUBE_HALF + success_lift`` = 0.065 m by default, i.e.
the cube has been lifted 4 cm off the table. (robomimic's Lift tests ``cube z > table + 0.04`` for a cube of
half-size ~0.021, a ~2 cm lift; ours is stricter.)

Observations (:meth:`LiftEnv.observe`): ``eef_pos`` (3), ``eef_rot6d`` (6), ``eef_quat`` (4, wxyz, w >= 0),
``gripper_width`` (1, m), ``cube_pos`` (3), ``cube_quat`` (4, wxyz, w >= 0), ``eef_to_cube`` (3,
cube_pos - eef_pos) and ``obs`` = concatenation of :data:`OBS_KEYS` (20 dims).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dp_jax import rotation
from envs._mjx import mjx
from envs.lift_mjx import model as lift_model

OBS_KEYS = ("eef_pos", "eef_rot6d", "gripper_width", "cube_pos", "cube_quat", "eef_to_cube")
OBS_DIMS = {"eef_pos": 3, "eef_rot6d": 6, "gripper_width": 1, "cube_pos": 3, "cube_quat": 4, "eef_to_cube": 3}
OBS_DIM = sum(OBS_DIMS[k] for k in OBS_KEYS)
ACTION_DIM = 10

# Static kinematic tables of the MJCF's chain (float64 numpy, cast at use).
_LINK_POS = np.stack([p for p, _ in lift_model.link_frames()])
_LINK_ROT = np.stack(
    [
        np.array([[1, 0, 0], [0, np.cos(al), -np.sin(al)], [0, np.sin(al), np.cos(al)]])
        for _, _, al in lift_model.PANDA_DH
    ]
)
_HAND_POS = lift_model.hand_frame()[0]
_c, _s = np.cos(lift_model.HAND_YAW), np.sin(lift_model.HAND_YAW)
_HAND_ROT = np.array([[_c, -_s, 0.0], [_s, _c, 0.0], [0.0, 0.0, 1.0]])


def forward_kinematics(q):
    """(7,) joint angles -> (tcp_pos (3,), tcp_rot (3, 3), joint_origins (7, 3), joint_axes (7, 3)), world frame.

    The same chain as the MJCF (base at the origin): body i = parent * (pos_i, RotX(alpha_i)) * RotZ(q_i).
    """
    dtype = q.dtype
    pos = jnp.zeros(3, dtype)
    rot = jnp.eye(3, dtype=dtype)
    origins, axes = [], []
    for i in range(7):
        pos = pos + rot @ jnp.asarray(_LINK_POS[i], dtype)
        rot = rot @ jnp.asarray(_LINK_ROT[i], dtype)
        origins.append(pos)
        axes.append(rot[:, 2])
        rot = rot @ rotation.rotation_about_z(q[i])
    pos = pos + rot @ jnp.asarray(_HAND_POS, dtype)
    rot = rot @ jnp.asarray(_HAND_ROT, dtype)
    pos = pos + rot[:, 2] * lift_model.TCP_OFFSET
    return pos, rot, jnp.stack(origins), jnp.stack(axes)


def pose_error(pos, rot, target_pos, target_rot):
    """(6,) [position error (m), rotation error as a world-frame rotation vector (rad)] from current to target."""
    return jnp.concatenate([target_pos - pos, rotation.matrix_to_axis_angle(target_rot @ rot.T)])


def ik_step(q, target_pos, target_rot, damping=0.05, nullspace_gain=0.1, max_step=0.3):
    """One damped-least-squares IK iteration: (7,) q -> (7,) q, clamped to the joint limits."""
    pos, rot, origins, axes = forward_kinematics(q)
    jac = jnp.concatenate([jnp.cross(axes, pos - origins).T, axes.T], axis=0)  # (6, 7) geometric
    err = pose_error(pos, rot, target_pos, target_rot)
    # Clamp the Cartesian step so far targets are approached along a straight line, not through a wild jump.
    err = jnp.concatenate([_clip_norm(err[:3], 0.1), _clip_norm(err[3:], 0.5)])
    eye6 = jnp.eye(6, dtype=q.dtype)
    dq = jac.T @ jnp.linalg.solve(jac @ jac.T + damping**2 * eye6, err)
    # Null-space pull toward the home posture (resolves the 7th DoF). The projector uses an almost undamped
    # pseudo-inverse: the damped one leaks the pull into the task space (a ~1 mm steady error at damping 0.05).
    jpinv = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-4 * eye6, eye6)
    home = jnp.asarray(lift_model.HOME_QPOS, q.dtype)
    dq = dq + (jnp.eye(7, dtype=q.dtype) - jpinv @ jac) @ (nullspace_gain * (home - q))
    dq = _clip_norm(dq, max_step)
    lo = jnp.asarray(lift_model.JOINT_LOWER, q.dtype) + 1e-3
    hi = jnp.asarray(lift_model.JOINT_UPPER, q.dtype) - 1e-3
    return jnp.clip(q + dq, lo, hi)


def solve_ik(q_seed, target_pos, target_rot, n_iters=5, damping=0.05, nullspace_gain=0.1):
    """``n_iters`` DLS iterations from ``q_seed`` (7,) toward the TCP pose target; returns (7,) joint angles."""

    def body(_, q):
        return ik_step(q, target_pos, target_rot, damping, nullspace_gain)

    return jax.lax.fori_loop(0, n_iters, body, q_seed)


def _clip_norm(x, max_norm):
    n = jnp.linalg.norm(x)
    return x * jnp.minimum(1.0, max_norm / jnp.maximum(n, 1e-9))


@struct.dataclass
class LiftState:
    """Batchable environment state.

    Attributes:
      data: the MJX physics state.
      q_target: (7,) current joint position targets (the IK solution of the last action), radians.
      t: () int32 control steps taken since reset.
    """

    data: mjx.Data
    q_target: jax.Array
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class LiftConfig:
    control_hz: float = 10.0
    ik_iters: int = 5
    ik_damping: float = 0.05
    cube_xy_range: float = 0.1  # cube centre uniform in nominal (0.5, 0) +- this, metres
    cube_yaw_range: float = np.pi  # yaw uniform in +- this, radians
    init_qpos_noise: float = 0.02  # uniform +- noise on the home joint angles, radians
    success_lift: float = 0.04  # metres above the cube's resting height
    max_steps: int = 100  # episode limit in control steps (for users; step() does not stop by itself)


class LiftEnv:
    """The MJX Lift environment. All methods are pure functions of their arguments (jit/vmap them)."""

    def __init__(self, config: LiftConfig = LiftConfig()):
        self.config = config
        self.mj_model = lift_model.load_mj_model()
        self.mjx_model = mjx.put_model(self.mj_model)
        self.dt = float(self.mj_model.opt.timestep)
        self.n_substeps = round(1.0 / (config.control_hz * self.dt))
        m = self.mj_model
        adr = lambda name: int(m.jnt_qposadr[m.joint(name).id])
        self._arm_qadr = np.array([adr(f"joint{i + 1}") for i in range(7)])
        self._finger_qadr = np.array([adr("finger_left"), adr("finger_right")])
        self._cube_qadr = adr("cube")
        self._cube_vadr = int(m.jnt_dofadr[m.joint("cube").id])
        self._tcp_id = int(m.site("tcp").id)
        self.table_z = 0.0
        self.success_height = self.table_z + lift_model.CUBE_HALF + config.success_lift

    # ----- reset -----
    def reset_to(self, cube_xy, cube_yaw, arm_qpos=None) -> LiftState:
        """Deterministic reset: cube centre at (x, y) metres with yaw radians, arm at ``arm_qpos`` (7,) or home."""
        arm_qpos = jnp.asarray(lift_model.HOME_QPOS, jnp.float32) if arm_qpos is None else arm_qpos
        data = mjx.make_data(self.mjx_model)
        qpos = data.qpos
        qpos = qpos.at[self._arm_qadr].set(arm_qpos)
        qpos = qpos.at[self._finger_qadr].set(lift_model.FINGER_MAX)
        c = self._cube_qadr
        qpos = qpos.at[c : c + 3].set(jnp.array([cube_xy[0], cube_xy[1], lift_model.CUBE_HALF]))
        qpos = qpos.at[c + 3 : c + 7].set(jnp.array([jnp.cos(cube_yaw / 2), 0.0, 0.0, jnp.sin(cube_yaw / 2)]))
        ctrl = jnp.concatenate([arm_qpos, jnp.full(2, lift_model.FINGER_MAX)])
        data = mjx.forward(self.mjx_model, data.replace(qpos=qpos, ctrl=ctrl))
        return LiftState(data=data, q_target=arm_qpos, t=jnp.zeros((), jnp.int32))

    def reset(self, key) -> LiftState:
        """Random reset: cube xy, yaw and a small arm-posture perturbation drawn from ``key``."""
        cfg = self.config
        k_xy, k_yaw, k_q = jax.random.split(key, 3)
        xy = jnp.array(lift_model.CUBE_NOMINAL_XY) + jax.random.uniform(
            k_xy, (2,), minval=-cfg.cube_xy_range, maxval=cfg.cube_xy_range
        )
        yaw = jax.random.uniform(k_yaw, (), minval=-cfg.cube_yaw_range, maxval=cfg.cube_yaw_range)
        q = jnp.asarray(lift_model.HOME_QPOS, jnp.float32) + jax.random.uniform(
            k_q, (7,), minval=-cfg.init_qpos_noise, maxval=cfg.init_qpos_noise
        )
        return self.reset_to(xy, yaw, q)

    # ----- step -----
    def action_to_targets(self, state: LiftState, action):
        """(10,) action -> ((7,) joint targets from IK, () finger position target in metres)."""
        target_rot = rotation.rot6d_to_matrix(action[3:9])
        q_new = solve_ik(state.q_target, action[:3], target_rot, self.config.ik_iters, self.config.ik_damping)
        grip = jnp.clip(action[9], -1.0, 1.0)
        finger = lift_model.FINGER_MAX * (1.0 - grip) / 2.0
        return q_new, finger

    def step(self, state: LiftState, action) -> LiftState:
        """Apply one (10,) absolute-pose action for one control period (``n_substeps`` physics steps)."""
        q_new, finger = self.action_to_targets(state, action)
        q_old = state.q_target
        n = self.n_substeps

        def substep(data, i):
            alpha = (i + 1).astype(q_new.dtype) / n
            ctrl = jnp.concatenate([q_old + alpha * (q_new - q_old), jnp.stack([finger, finger])])
            return mjx.step(self.mjx_model, data.replace(ctrl=ctrl)), None

        data, _ = jax.lax.scan(substep, state.data, jnp.arange(n))
        return LiftState(data=data, q_target=q_new, t=state.t + 1)

    # ----- read-outs -----
    def observe(self, state: LiftState) -> dict:
        d = state.data
        eef_pos = d.site_xpos[self._tcp_id]
        eef_rot = d.site_xmat[self._tcp_id].reshape(3, 3)
        c = self._cube_qadr
        cube_pos = d.qpos[c : c + 3]
        cube_quat = d.qpos[c + 3 : c + 7]
        cube_quat = jnp.where(cube_quat[:1] < 0, -cube_quat, cube_quat)
        out = {
            "eef_pos": eef_pos,
            "eef_rot6d": rotation.matrix_to_rot6d(eef_rot),
            "eef_quat": rotation.matrix_to_quat(eef_rot),
            "gripper_width": jnp.sum(d.qpos[self._finger_qadr])[None],
            "cube_pos": cube_pos,
            "cube_quat": cube_quat,
            "eef_to_cube": cube_pos - eef_pos,
        }
        out["obs"] = jnp.concatenate([out[k] for k in OBS_KEYS])
        return out

    def success(self, state: LiftState):
        """() bool: the cube's centre is above ``success_height`` (0.065 m: lifted 4 cm)."""
        return state.data.qpos[self._cube_qadr + 2] > self.success_height
