"""Push-T physics in MuJoCo/MJX that reproduces gym-pusht's pymunk simulation (pure-functional, jit/vmap-able).

What is simulated (pymunk facts, see ``shared/docs/sim_notes.md``): no gravity, space damping 0 (every dynamic
body's velocity is removed at each 0.01 s physics step, i.e. quasi-static pushing), frictionless contacts, a
kinematic agent (circle r = 15) under the PD law ``v += (100 (a - p) - 20 v) dt`` with 10 physics steps per
10 Hz action, and a T block (mass 1, moment 3000 about its centre of gravity (0, 45) in the block frame) that
rotates about that centre of gravity. The block is confined by the arena walls (pymunk segments at 5 / 506 with
radius 2, i.e. inner faces at 7 and 504); the agent is not (kinematic bodies pass through static walls).

Model choices
-------------
* Units: 1 MuJoCo length unit = 1 pixel (the pymunk unit), masses as in pymunk (block 1), seconds; the block's
  rotational inertia is 3000 px^2. No conversion factor anywhere.
* Block: body whose frame is the block's **centre of gravity**; joints slide x, slide y, hinge z in that order,
  all at the body origin, so ``qpos[2:5] = (cog_x, cog_y, angle)``. The pymunk pose (body-frame origin) is
  ``origin = cog - R(angle) @ (0, 45)`` (see :func:`cog_from_pose` / :func:`pose_from_cog`). Geoms: two boxes
  (bar 120x30 centred at (0, -30), stem 30x90 centred at (0, 30) relative to the COG; 40 thick in z).
* Agent: a sphere r = 15 in the z = 0 plane on two slide joints, very heavy (1e6) so that contacts do not
  change its velocity. It is kinematic as in pymunk: its velocity is set before every physics step and its
  position is integrated by us with the PD law (MJX's own update of the agent is overwritten).
* No floor; only the two agent-block pairs collide (explicit ``<pair>`` s, condim 1 = frictionless).
* Damping: instead of joint damping, the block's velocity is set to zero before every physics step, exactly
  pymunk's ``damping = 0``. The block's new velocity is then the contact solver's answer, as in chipmunk.
* Step order (the chipmunk order, shifted): state = (agent p, block q, agent velocity v of the last physics
  step). One physics step: contacts are found at (p, q) and solved with the agent moving at v and the block at
  rest -> block velocity u; q += u dt; then the PD update v' = v + (kp (a - p) - kv v) dt and p += v' dt.
  This is what chipmunk computes (its block moves with the velocity solved at the end of the previous step from
  the same positions and agent velocity), so no hidden block velocity is needed in the state.
* Contacts: chipmunk's contact law replaces MuJoCo's reference acceleration (``split_bias=True``, see
  :meth:`PushTPhysics._forward_split_bias`): per contact row ``aref = max(-Jv, 0)/dt + bias max(0, pen -
  slop)/dt^2``, i.e. the approach velocity is removed in one step (inelastic impulse) and 6.1 % of the
  penetration beyond chipmunk's 0.1 px slop is corrected per step (``bias = 1 - (0.9^60)^dt``, chipmunk's
  collisionBias/collisionSlop defaults), also when the agent retreats (chipmunk's separate bias velocities).
  This needs MJX's pipeline stages (``mujoco.mjx._src.forward.fwd_position`` ... ``solver.solve``) to patch
  ``efc_aref``: private API, checked with mujoco-mjx 3.17. Impedance 0.9999 (near-hard, the regularisation
  changes the solved velocity by ~1e-4 relative). The slop matters: without it (MuJoCo's own negative
  ``solref = (-bias/dt^2, -1/dt)``, ``split_bias=False``) a pushed contact settles at zero penetration and
  flickers on and off, and the median one-step error was ~300x worse (0.035 vs 1e-4 px).
  Newton solver (2 iterations, 4 line-search iterations: the same errors as 4/8), Euler, dt = 0.01 (pymunk's
  own step), 10 steps per action, warm start off.
* Walls: not in MJX (plane walls made the model ~9x slower). After the contact solve, the block's velocity is
  corrected against the 4 inner wall faces with chipmunk's law (target normal velocity >= bias * max(0, pen -
  slop) / dt at a penetrating vertex), taking each wall's 2 deepest hull vertices as contacts and solving that
  2-contact LCP exactly (walls in turn). It reproduces pymunk's push-out of a block started inside a wall,
  rotation included, to < 0.05 px; it ignores the coupling with the agent's contact (a block squeezed between
  agent and wall), which is rare in the data.
* The agent is not clamped: like pymunk's kinematic circle it goes wherever the PD target takes it.

Public API: :data:`PHYSICS` (a cached :class:`PushTPhysics`), :func:`make_model`, :func:`reset`,
:func:`reset_batch`, :func:`reset_from_seed`, :func:`reset_from_seeds`, :func:`step`, :func:`get_state5`,
:class:`PushTState`. Everything takes and returns pixels / radians in the pymunk convention
``[agent_x, agent_y, block_x, block_y, block_angle]`` (block x, y = body-frame origin).

Its jitted functions compile with :func:`dp_jax.sim_compiler_options` (MJX on the CPU needs them).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

import dp_jax
from envs._mjx import mjx
from envs._mjx import mjx_forward as _mjx_forward
from envs._mjx import mjx_solver as _mjx_solver
from envs.pusht_reference import BLOCK_COG_LOCAL, reference_initial_state, reset_pose_after_reference_reset

__all__ = [
    "AGENT_RADIUS",
    "BIAS_COEF",
    "DT",
    "KP",
    "KV",
    "N_SUBSTEPS",
    "PHYSICS",
    "SLOP",
    "WALL_HI",
    "WALL_LO",
    "PushTPhysics",
    "PushTState",
    "agent_pd_matrices",
    "agent_pd_rollout_numpy",
    "agent_velocity_from_frames",
    "cog_from_pose",
    "get_state5",
    "make_model",
    "model_xml",
    "pose_from_cog",
    "reset",
    "reset_batch",
    "reset_from_seed",
    "reset_from_seeds",
    "step",
]

DT = 0.01  # pymunk physics step (s)
N_SUBSTEPS = 10  # physics steps per 10 Hz action
KP, KV = 100.0, 20.0  # the agent's PD gains
AGENT_RADIUS = 15.0
BLOCK_MASS = 1.0
BLOCK_INERTIA = 3000.0  # px^2 * mass, about the centre of gravity (pymunk adds the bar's moment twice)
AGENT_MASS = 1e6  # kinematic in pymunk: heavy here, and its position is overwritten anyway
WALL_LO, WALL_HI = 7.0, 504.0  # inner faces of pymunk's wall segments (5 and 506, radius 2)
# chipmunk defaults: collisionBias = (1 - 0.1)^60, collisionSlop = 0.1
BIAS_COEF = 1.0 - (0.9**60) ** DT
SLOP = 0.1

# The block's convex hull in the centre-of-gravity frame (the T's 6 outer corners), for the walls.
_HULL_COG = np.array([[-60, 0], [60, 0], [60, 30], [-60, 30], [-15, 120], [15, 120]], np.float64) - BLOCK_COG_LOCAL
_WALLS = np.array(  # (normal_x, normal_y, offset): the inside is normal . x >= offset
    [[1.0, 0.0, WALL_LO], [-1.0, 0.0, -WALL_HI], [0.0, 1.0, WALL_LO], [0.0, -1.0, -WALL_HI]], np.float64
)


def model_xml(
    timestep: float = DT,
    solref: tuple[float, float] | None = None,
    solimp: tuple[float, ...] = (0.9999, 0.9999, 0.001, 0.5, 2.0),
    iterations: int = 2,
    ls_iterations: int = 4,
    solver: str = "Newton",
    agent_radius: float = AGENT_RADIUS,
    margin: float = 0.0,
    gap: float = 0.0,
) -> str:
    """The MJCF text of the Push-T scene (see the module docstring for the choices)."""
    if solref is None:
        solref = (-BIAS_COEF / timestep**2, -1.0 / timestep)
    sr = " ".join(f"{x:.9g}" for x in solref)
    si = " ".join(f"{x:.9g}" for x in solimp)
    pair = f'condim="1" solref="{sr}" solimp="{si}" margin="{margin:.9g}" gap="{gap:.9g}"'
    # Box centres relative to the COG: bar (0, 15) - (0, 45), stem (0, 75) - (0, 45).
    return f"""
<mujoco model="pusht_mjx">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.9g}" gravity="0 0 0" integrator="Euler" solver="{solver}"
          iterations="{iterations}" ls_iterations="{ls_iterations}" cone="pyramidal" jacobian="dense">
    <flag frictionloss="disable" equality="disable" limit="disable" actuation="disable" spring="disable" damper="disable"
          warmstart="disable"/>
  </option>
  <worldbody>
    <body name="agent">
      <joint name="agent_x" type="slide" axis="1 0 0"/>
      <joint name="agent_y" type="slide" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="{AGENT_MASS:.9g}" diaginertia="1 1 1"/>
      <geom name="agent" type="sphere" size="{agent_radius:.9g}" contype="0" conaffinity="0"/>
    </body>
    <body name="block">
      <joint name="block_x" type="slide" axis="1 0 0"/>
      <joint name="block_y" type="slide" axis="0 1 0"/>
      <joint name="block_rot" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{BLOCK_MASS:.9g}" diaginertia="{BLOCK_INERTIA:.9g} {BLOCK_INERTIA:.9g} {BLOCK_INERTIA:.9g}"/>
      <geom name="bar" type="box" pos="0 -30 0" size="60 15 20" contype="0" conaffinity="0"/>
      <geom name="stem" type="box" pos="0 30 0" size="15 45 20" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="agent" geom2="bar" {pair}/>
    <pair geom1="agent" geom2="stem" {pair}/>
  </contact>
</mujoco>
"""


@struct.dataclass
class PushTState:
    """MJX data (qpos = [agent_x, agent_y, cog_x, cog_y, angle]) and the agent's velocity of its last physics
    step (px/s), which the PD law and the next contact solve need."""

    data: mjx.Data
    agent_vel: jax.Array  # (2,)


def _rot(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def cog_from_pose(pose):
    """(..., 3) pymunk block pose (origin x, y, angle) -> (..., 3) (cog x, cog y, angle)."""
    pose = jnp.asarray(pose)
    cog = pose[..., :2] + _rot(pose[..., 2]) @ jnp.asarray(BLOCK_COG_LOCAL, pose.dtype)
    return jnp.concatenate([cog, pose[..., 2:3]], -1)


def pose_from_cog(q):
    """(..., 3) (cog x, cog y, angle) -> (..., 3) pymunk block pose (origin x, y, angle)."""
    q = jnp.asarray(q)
    origin = q[..., :2] - _rot(q[..., 2]) @ jnp.asarray(BLOCK_COG_LOCAL, q.dtype)
    return jnp.concatenate([origin, q[..., 2:3]], -1)


class PushTPhysics:
    """The compiled MJX model and jitted reset/step. All methods are pure; ``step``/``reset`` vmap."""

    def __init__(
        self,
        n_substeps: int = N_SUBSTEPS,
        walls: bool = True,
        split_bias: bool = True,
        bias_coef: float = BIAS_COEF,
        slop: float = SLOP,
        **xml_kwargs,
    ):
        self.xml = model_xml(**xml_kwargs)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        # chipmunk's contact law (see _forward_split_bias); False: MuJoCo's own soft contacts with solref
        self.split_bias = bool(split_bias)
        self.bias_coef = float(bias_coef)
        self.slop = float(slop)
        self.model = mjx.put_model(self.mj_model, impl="jax")
        self.dt = float(self.mj_model.opt.timestep)
        # Physics steps per pymunk step (dt may be a divisor of 0.01; the agent keeps the 0.01 s PD law).
        self.sub_per_pd = max(1, round(DT / self.dt))
        self.n_substeps = int(n_substeps)
        self.walls = bool(walls)
        self._data0 = mjx.make_data(self.model, impl="jax")

    # ---------------------------------------------------------------------------------------------------------
    def reset(self, state5, agent_vel=None) -> PushTState:
        """(5,) [agent_x, agent_y, block_x, block_y, block_angle] (pymunk pose, px/rad) -> PushTState, placed
        exactly (no physics step). ``agent_vel`` (2,) defaults to zero (as after a pymunk reset)."""
        state5 = jnp.asarray(state5, jnp.float32)
        qpos = jnp.concatenate([state5[:2], cog_from_pose(state5[2:5])])
        v = jnp.zeros(2, jnp.float32) if agent_vel is None else jnp.asarray(agent_vel, jnp.float32)
        d = self._data0.replace(qpos=qpos, qvel=jnp.zeros(5, jnp.float32))
        return PushTState(data=d, agent_vel=v)

    def get_state5(self, state: PushTState):
        q = state.data.qpos
        return jnp.concatenate([q[:2], pose_from_cog(q[2:5])])

    # ---------------------------------------------------------------------------------------------------------
    def _walls(self, q, u):
        """Wall correction of the block velocity u = (vx, vy, w) at COG pose q.

        For each of the 4 walls (in turn) its 2 deepest hull vertices are contacts (an edge lying on a wall has
        two) with chipmunk's target: normal velocity >= bias * max(0, pen - slop) / dt for a vertex with pen > 0.
        The 2-contact LCP of one wall is solved exactly by enumerating its active sets (none, one, both), which
        is what chipmunk's iterated, clamped impulses converge to."""
        R = _rot(q[2])
        r = jnp.asarray(_HULL_COG, u.dtype) @ R.T  # (6, 2) lever arms (world frame)
        walls = np.asarray(_WALLS)
        dist = (r + q[:2]) @ jnp.asarray(walls[:, :2].T, u.dtype) - jnp.asarray(walls[:, 2], u.dtype)  # (6, 4)
        order = jnp.argsort(dist, axis=0)[:2]  # (2, 4): the two deepest vertices of each wall
        dist2 = jnp.take_along_axis(dist, order, 0)  # (2, 4)
        im, ii = 1.0 / BLOCK_MASS, 1.0 / BLOCK_INERTIA
        for w in range(4):
            n = walls[w, :2]
            rw = r[order[:, w]]  # (2, 2)
            rxn = rw[:, 0] * n[1] - rw[:, 1] * n[0]  # (2,)
            d = dist2[:, w]
            bias = jnp.where(d < 0.0, BIAS_COEF * jnp.maximum(0.0, -d - SLOP) / DT, -jnp.inf)
            vn = n[0] * u[0] + n[1] * u[1] + u[2] * rxn
            rhs = jnp.where(d < 0.0, bias - vn, -jnp.inf)  # needed normal velocity change (-inf: no contact)
            k11, k22, k12 = im + ii * rxn[0] ** 2, im + ii * rxn[1] ** 2, im + ii * rxn[0] * rxn[1]
            # one contact active
            l1 = jnp.maximum(rhs[0], 0.0) / k11
            l2 = jnp.maximum(rhs[1], 0.0) / k22
            ok1 = k12 * l1 >= rhs[1]
            ok2 = k12 * l2 >= rhs[0]
            # both active
            det = jnp.maximum(k11 * k22 - k12 * k12, 1e-9 * k11 * k22)
            b1 = jnp.where(jnp.isfinite(rhs[0]), rhs[0], 0.0)
            b2 = jnp.where(jnp.isfinite(rhs[1]), rhs[1], 0.0)
            lb1 = jnp.maximum((k22 * b1 - k12 * b2) / det, 0.0)
            lb2 = jnp.maximum((k11 * b2 - k12 * b1) / det, 0.0)
            lam1 = jnp.where(ok1, l1, jnp.where(ok2, 0.0, lb1))
            lam2 = jnp.where(ok1, 0.0, jnp.where(ok2, l2, lb2))
            # (neither needed: rhs <= 0 -> l1 = 0 and ok1 holds since k12 * 0 >= rhs[1])
            lam = jnp.stack([lam1, lam2])
            u = u + jnp.stack([n[0] * im * lam.sum(), n[1] * im * lam.sum(), ii * (rxn * lam).sum()])
        return u

    def _forward_split_bias(self, d: mjx.Data) -> mjx.Data:
        """mjx.forward with chipmunk's contact law in place of MuJoCo's reference acceleration.

        chipmunk solves, per contact, an inelastic impulse (relative normal velocity >= 0) and, separately,
        a "bias" impulse on pseudo-velocities in which the kinematic agent is at rest (normal pseudo-velocity
        >= bias * max(0, pen - slop) / dt), both with accumulated impulses clamped >= 0; positions move with
        the sum. With the block at rest the target relative normal velocity is thus
        ``max(Jv, 0) + bias max(0, -dist - slop) / dt`` (Jv = initial relative normal velocity), i.e.
        ``aref = max(-Jv, 0) / dt + bias max(0, -dist - slop) / dt^2``. MuJoCo's own ``-b Jv - k imp pos`` has
        no slop (a contact pushed exactly to zero penetration flickers on and off) and lets a retreating agent
        cancel the push-out of a penetrated block."""
        m = self.model
        d = _mjx_forward.fwd_position(m, d)
        impl = d._impl
        if impl.efc_J.size:
            jv = impl.efc_J @ d.qvel
            pen = -impl.efc_pos  # efc_pos = dist (includemargin 0); inactive rows have J = 0 and pos = 0
            aref = jnp.maximum(-jv, 0.0) / self.dt + self.bias_coef * jnp.maximum(pen - self.slop, 0.0) / (
                self.dt * self.dt
            )
            d = d.tree_replace({"_impl.efc_aref": aref})
        d = _mjx_forward.fwd_velocity(m, d)
        d = _mjx_forward.fwd_actuation(m, d)
        d = _mjx_forward.fwd_acceleration(m, d)
        if d._impl.efc_J.size == 0:
            return d.replace(qacc=d.qacc_smooth)
        return _mjx_solver.solve(m, d)

    def _physics_step(self, d: mjx.Data, v, v_next):
        """One MJX step at d.qpos with the agent moving at v and the block at rest; returns the new block
        coordinates and velocity; the agent moves at v_next (its PD velocity for this step)."""
        q = d.qpos[2:5]
        d = d.replace(qvel=jnp.concatenate([v, jnp.zeros(3, v.dtype)]))
        if self.split_bias:
            d = self._forward_split_bias(d)
        else:
            d = mjx.forward(self.model, d)
        u = d.qacc[2:5] * self.dt  # block starts at rest: damping 0
        if self.walls:
            u = self._walls(q, u)
        q_new = q + u * self.dt
        p_new = d.qpos[:2] + v_next * self.dt
        return d.replace(qpos=jnp.concatenate([p_new, q_new]), qvel=jnp.concatenate([v_next, u]))

    def step(self, state: PushTState, action) -> PushTState:
        """One 10 Hz env step: ``n_substeps`` pymunk physics steps toward the absolute target ``action`` (px)."""
        a = jnp.asarray(action, jnp.float32)

        def pd_step(carry, _):
            d, v = carry
            p = d.qpos[:2]
            v_next = v + (KP * (a - p) - KV * v) * DT
            for _k in range(self.sub_per_pd):
                d = self._physics_step(d, v, v_next)
                # with dt < 0.01 the agent moves in sub-steps at its (constant) PD velocity
                v = v_next
            return (d, v_next), None

        (d, v), _ = jax.lax.scan(pd_step, (state.data, state.agent_vel), None, length=self.n_substeps)
        return PushTState(data=d, agent_vel=v)

    # ---------------------------------------------------------------------------------------------------------
    @functools.cached_property
    def jit_step(self):
        return dp_jax.sim_jit(self.step)

    @functools.cached_property
    def jit_step_batch(self):
        return dp_jax.sim_jit(jax.vmap(self.step))

    @functools.cached_property
    def jit_reset_batch(self):
        return dp_jax.sim_jit(jax.vmap(self.reset))


@functools.cache
def _physics() -> PushTPhysics:
    return PushTPhysics()


class _Lazy:
    def __getattr__(self, name):
        return getattr(_physics(), name)


PHYSICS = _Lazy()  # module-level cached default model (built on first use)


def make_model(**kwargs):
    """-> (mjx.Model, PushTPhysics). Without kwargs the cached default physics."""
    phys = _physics() if not kwargs else PushTPhysics(**kwargs)
    return phys.model, phys


def reset(state5, agent_vel=None) -> PushTState:
    """Place agent and block exactly at ``state5`` (pymunk convention); jit/vmap-able."""
    return _physics().reset(state5, agent_vel)


def reset_batch(states5, agent_vel=None) -> PushTState:
    """(N, 5) -> batched PushTState (leading axis N)."""
    states5 = jnp.asarray(states5, jnp.float32)
    if agent_vel is None:
        agent_vel = jnp.zeros((states5.shape[0], 2), jnp.float32)
    return jax.vmap(_physics().reset)(states5, jnp.asarray(agent_vel, jnp.float32))


def _paper_reset_state5(seed: int) -> np.ndarray:
    s = reference_initial_state(int(seed))
    return np.concatenate([s[:2], reset_pose_after_reference_reset(s)])


def reset_from_seed(seed: int) -> PushTState:
    """The paper protocol's initial state for ``seed``: the original env's draw passed through gym-pusht's
    ``reset_to_state`` (position, then angle: rotation about the COG moves the origin). The one physics step
    pymunk runs at reset needs no emulation: its only effect, a push-out velocity if agent and block overlap,
    is what our first physics step computes from the same positions."""
    return reset(_paper_reset_state5(seed))


def reset_from_seeds(seeds) -> PushTState:
    return reset_batch(np.stack([_paper_reset_state5(s) for s in seeds]))


def step(state: PushTState, action) -> PushTState:
    """One 10 Hz action (absolute pixel target (2,)); jit/vmap-able."""
    return _physics().step(state, action)


def get_state5(state: PushTState):
    """(5,) [agent_x, agent_y, block_x, block_y, block_angle] in the pymunk convention (block x, y = the block
    frame's origin, not the centre of gravity; angle not wrapped). Works batched."""
    q = state.data.qpos
    return jnp.concatenate([q[..., :2], pose_from_cog(q[..., 2:5])], -1)


def agent_pd_rollout_numpy(p0, v0, actions, n_substeps: int = N_SUBSTEPS):
    """Reference numpy integration of pymunk's agent (no contacts): returns (T, 2) positions after each action
    and the final velocity. Float64."""
    p = np.asarray(p0, np.float64).copy()
    v = np.asarray(v0, np.float64).copy()
    out = []
    for a in np.asarray(actions, np.float64):
        for _ in range(n_substeps):
            v = v + (KP * (a - p) - KV * v) * DT
            p = p + v * DT
        out.append(p.copy())
    return np.stack(out), v


def agent_pd_matrices(n_substeps: int = N_SUBSTEPS):
    """(A, b), float64: one env step of the agent's PD law per axis, ``[p, v]' = A [p, v] + b a``."""
    a1 = np.array([[1.0 - KP * DT * DT, DT * (1.0 - KV * DT)], [-KP * DT, 1.0 - KV * DT]])
    b1 = np.array([KP * DT * DT, KP * DT])
    A, b = np.eye(2), np.zeros(2)
    for _ in range(n_substeps):
        A, b = a1 @ A, a1 @ b + b1
    return A, b


def agent_velocity_from_frames(p_prev, p, a_prev, n_substeps: int = N_SUBSTEPS):
    """The agent's velocity at frame t from frames t-1, t and action t-1, by inverting the (contact-free, linear)
    PD law exactly: p_t = A00 p_{t-1} + A01 v_{t-1} + b0 a_{t-1} gives v_{t-1}, then v_t = A10 p_{t-1} +
    A11 v_{t-1} + b1 a_{t-1}. Broadcasts over leading axes; float64."""
    A, b = agent_pd_matrices(n_substeps)
    p_prev, p, a_prev = (np.asarray(x, np.float64) for x in (p_prev, p, a_prev))
    v_prev = (p - A[0, 0] * p_prev - b[0] * a_prev) / A[0, 1]
    return A[1, 0] * p_prev + A[1, 1] * v_prev + b[1] * a_prev
