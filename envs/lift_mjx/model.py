"""MJCF of the Lift scene: a mesh-free Panda-like 7-DoF arm with a parallel gripper, a table plane and a cube.

Kinematics follow Franka Emika's published modified-DH table (Craig convention: each row is
``RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)``):

=====  ========  =======  ========
joint  a (m)     d (m)    alpha
=====  ========  =======  ========
1      0         0.333    0
2      0         0        -pi/2
3      0         0.316    pi/2
4      0.0825    0        pi/2
5      -0.0825   0.384    -pi/2
6      0         0        pi/2
7      0.088     0        pi/2
flange 0         0.107    0
=====  ========  =======  ========

so body ``i`` sits at ``(a, -d sin(alpha), d cos(alpha))`` in its parent with orientation ``RotX(alpha)`` and a
hinge about its local z axis. Joint limits are the datasheet's; link masses are Franka's identified values
(Gaz et al. 2019, rounded); inertias are rough (solid-cylinder-like) since gravity compensation (``gravcomp``,
as on the real robot's torque interface) removes their static effect. The hand is mounted at the flange rotated
-45 degrees about z (as on the real Panda), its fingers slide along the hand's y axis (0..0.04 m each, opening
0..0.08 m), and the tool centre point site ``tcp`` is 0.1034 m below the flange along the hand's z axis
(between the finger pads).

Units: metres, kilograms, radians, seconds. The world frame has z up; the table top is the plane z = 0 and the
arm's base stands on it at the origin.

Speed choices for MJX: arm geoms are visual only (contype = conaffinity = 0). Collisions are given as explicit
pairs only: cube-table (box-plane), and each finger pad with the cube (box-box, condim 4). No arm-table, hand-cube
or self collisions: nothing stops the arm from passing through the table or the cube with its palm, so a policy
is not physically prevented from such motions (the expert never makes them). Solver: Newton, elliptic friction
cone with impratio 10 so a grasped cube does not creep, implicitfast integration at dt 5 ms.
"""

from __future__ import annotations

import math

import numpy as np

# (a, d, alpha) per joint, Franka's modified DH.
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
HAND_YAW = -math.pi / 4  # hand mounted at -45 degrees about the flange z axis
TCP_OFFSET = 0.1034  # tool centre point below the flange (hand frame z)
FINGER_BASE_Z = 0.0584  # finger bodies in the hand frame
FINGER_MAX = 0.04  # each finger's slide range (m): gripper width 0..0.08

JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
TORQUE_LIMIT = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # N m, datasheet
LINK_MASS = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)  # kg, links 1..7
HAND_MASS = 0.73
FINGER_MASS = 0.015
# "ready" posture: gripper pointing down in front of the robot.
HOME_QPOS = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])

CUBE_HALF = 0.025  # 0.05 m cube
CUBE_MASS = 0.1
CUBE_NOMINAL_XY = (0.5, 0.0)

# Joint PD (position actuators, N m / rad) and damping (N m s / rad); stiff enough for ~1 mm tracking.
JOINT_KP = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 80.0)
JOINT_KV = (60.0, 60.0, 60.0, 60.0, 20.0, 12.0, 6.0)
ARMATURE = 0.1
FINGER_KP = 400.0  # N / m; squeezing a 0.05 m cube with target 0 gives 10 N per finger
FINGER_KV = 10.0
FINGER_FORCE = 20.0
FINGER_FRICTION = 1.5
PAD_SOLREF = "0.02 1"  # finger-cube contact time constant (s), damping ratio; 0.01 oscillates at dt 5 ms
PAD_SOLIMP = "0.9 0.95 0.001"  # MuJoCo's default impedance
CONE = "elliptic"  # with impratio > 1: grasped objects do not creep (pyramidal slipped ~4 mm/s)
IMPRATIO = 10.0  # frictional-to-normal impedance ratio; stiffens friction against slip

# Measured (C MuJoCo, same model): dt 0.01 throws the grasped cube; the elliptic cone with impratio 10 diverges
# with 6 solver iterations and is stable with 10. Elliptic costs ~2x pyramidal in MJX.
TIMESTEP = 0.005
SOLVER_ITERATIONS = 10
LS_ITERATIONS = 10


def _fmt(x) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.atleast_1d(x))


def _quat_rotx(alpha: float) -> np.ndarray:
    return np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])


def link_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    """(pos, wxyz quat) of each link body in its parent, links 1..7 (from the DH table)."""
    frames = []
    for a, d, alpha in PANDA_DH:
        pos = np.array([a, -d * math.sin(alpha), d * math.cos(alpha)])
        frames.append((np.where(np.abs(pos) < 1e-12, 0.0, pos), _quat_rotx(alpha)))
    return frames


def hand_frame() -> tuple[np.ndarray, np.ndarray]:
    """(pos, wxyz quat) of the hand body in link 7."""
    return np.array([0.0, 0.0, FLANGE_D]), np.array([math.cos(HAND_YAW / 2), 0.0, 0.0, math.sin(HAND_YAW / 2)])


def _link_geom(child_pos: np.ndarray, radius: float) -> str:
    """A visual capsule from the body origin to the child's origin (or a sphere when they coincide)."""
    if np.linalg.norm(child_pos) < 1e-6:
        return f'<geom type="sphere" size="{radius}" class="visual"/>'
    return f'<geom type="capsule" fromto="0 0 0 {_fmt(child_pos)}" size="{radius}" class="visual"/>'


def make_mjcf() -> str:
    """The scene's MJCF as a string."""
    frames = link_frames()
    hand_pos, hand_quat = hand_frame()
    radii = (0.06, 0.06, 0.06, 0.055, 0.05, 0.045, 0.04)
    child_pos = [frames[i + 1][0] for i in range(6)] + [hand_pos]

    hand = f"""
          <body name="hand" pos="{_fmt(hand_pos)}" quat="{_fmt(hand_quat)}" gravcomp="1">
            <inertial pos="0 0 0.03" mass="{HAND_MASS}" diaginertia="0.003 0.0005 0.003"/>
            <geom type="box" size="0.02 0.09 0.03" pos="0 0 0.03" class="visual"/>
            <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 1"/>
            <body name="left_finger" pos="0 0 {FINGER_BASE_Z}" gravcomp="1">
              <inertial pos="0 0.005 0.03" mass="{FINGER_MASS}" diaginertia="2e-6 2e-6 1e-6"/>
              <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" class="finger"/>
              <geom name="left_pad" type="box" size="0.01 0.005 0.025" pos="0 0.005 0.03" class="pad"/>
            </body>
            <body name="right_finger" pos="0 0 {FINGER_BASE_Z}" gravcomp="1">
              <inertial pos="0 -0.005 0.03" mass="{FINGER_MASS}" diaginertia="2e-6 2e-6 1e-6"/>
              <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" class="finger"/>
              <geom name="right_pad" type="box" size="0.01 0.005 0.025" pos="0 -0.005 0.03" class="pad"/>
            </body>
          </body>"""

    # Nest links 1..7 innermost-last.
    body = hand
    for i in reversed(range(7)):
        pos, quat = frames[i]
        m = LINK_MASS[i]
        inertia = m * 0.004  # ~ solid cylinder r 0.06, l 0.2 about its axes, order of magnitude only
        body = f"""
      <body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">
        <inertial pos="{_fmt(child_pos[i] / 2)}" mass="{m}"
                  diaginertia="{inertia:.4g} {inertia:.4g} {inertia:.4g}"/>
        <joint name="joint{i + 1}" range="{JOINT_LOWER[i]} {JOINT_UPPER[i]}"/>
        {_link_geom(child_pos[i], radii[i])}{body}
      </body>"""

    actuators = "\n".join(
        f'    <position name="act{i + 1}" joint="joint{i + 1}" kp="{JOINT_KP[i]}" kv="{JOINT_KV[i]}" '
        f'ctrlrange="{JOINT_LOWER[i]} {JOINT_UPPER[i]}" forcerange="{-TORQUE_LIMIT[i]} {TORQUE_LIMIT[i]}"/>'
        for i in range(7)
    )
    return f"""<mujoco model="lift_mjx">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="{CONE}"
          iterations="{SOLVER_ITERATIONS}" ls_iterations="{LS_ITERATIONS}"
          impratio="{IMPRATIO}"/>
  <default>
    <joint axis="0 0 1" armature="{ARMATURE}" damping="0"/>
    <geom contype="0" conaffinity="0"/>
    <default class="visual">
      <geom rgba="0.9 0.9 0.9 1"/>
    </default>
    <default class="finger">
      <joint armature="0.01" damping="0"/>
    </default>
    <default class="pad">
      <geom rgba="0.2 0.2 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" rgba="0.6 0.5 0.4 1"/>
    <geom name="base" type="capsule" fromto="0 0 0 0 0 0.14" size="0.07" class="visual"/>{body}
    <body name="cube" pos="{CUBE_NOMINAL_XY[0]} {CUBE_NOMINAL_XY[1]} {CUBE_HALF}">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="{CUBE_MASS}"
            rgba="0.8 0.1 0.1 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="cube" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="left_pad" geom2="cube" condim="4" solref="{PAD_SOLREF}" solimp="{PAD_SOLIMP}"
          friction="{FINGER_FRICTION} {FINGER_FRICTION} 0.01 0.0001 0.0001"/>
    <pair geom1="right_pad" geom2="cube" condim="4" solref="{PAD_SOLREF}" solimp="{PAD_SOLIMP}"
          friction="{FINGER_FRICTION} {FINGER_FRICTION} 0.01 0.0001 0.0001"/>
  </contact>
  <actuator>
{actuators}
    <position name="finger_left" joint="finger_left" kp="{FINGER_KP}" kv="{FINGER_KV}" ctrlrange="0 {FINGER_MAX}"
              forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>
    <position name="finger_right" joint="finger_right" kp="{FINGER_KP}" kv="{FINGER_KV}" ctrlrange="0 {FINGER_MAX}"
              forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>
  </actuator>
</mujoco>
"""


def load_mj_model():
    """Compile the scene with MuJoCo (imported here so the constants above need no simulator)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(make_mjcf())
