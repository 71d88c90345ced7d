"""MJX Push-T physics (envs/pusht_mjx/physics.py) against the pymunk law it reproduces and the human data."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dp_jax
from envs import pusht_reference as ref
from envs.pusht_mjx import physics as P

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"
N_BATCH = 6  # one vmapped batch size for all batched tests (each size is one compile)


@pytest.fixture(scope="module")
def phys():
    return P.PushTPhysics()


@pytest.fixture(scope="module")
def step1(phys):
    return dp_jax.sim_jit(phys.step)


@pytest.fixture(scope="module")
def stepv(phys):
    return dp_jax.sim_jit(jax.vmap(phys.step))


def _s5(state):
    return np.asarray(P.get_state5(state), np.float64)


def _pymunk_rollout(state5, actions):
    """gym-pusht from an exact state under actions -> (T, 5) states. After placing the state, one physics step
    with the agent at rest (what gym-pusht's reset does) gives pymunk the block velocity that our state implies
    (chipmunk moves positions before solving contacts, so that step moves nothing)."""
    env = ref.make_env("keypoint")
    env.reset(seed=0)
    ref.set_exact_state(env, state5)
    env.space.step(env.dt)
    out = []
    for a in actions:
        env.step(np.asarray(a, np.float64))
        out.append(ref.get_state(env))
    env.close()
    return np.stack(out)


def test_reset_places_exactly(phys):
    rng = np.random.default_rng(0)
    s5 = np.concatenate([rng.uniform(50, 450, (5, 2)), rng.uniform(100, 400, (5, 2)), rng.normal(0, 3, (5, 1))], 1)
    for s in s5:
        np.testing.assert_allclose(_s5(P.reset(s)), s, atol=2e-4)
    # batched, and the qpos layout: (agent, cog, angle) with cog = origin + R(angle) (0, 45)
    st = P.reset_batch(s5)
    np.testing.assert_allclose(np.asarray(P.get_state5(st)), s5, atol=2e-4)
    q = np.asarray(st.data.qpos)
    c, s_ = np.cos(s5[:, 4]), np.sin(s5[:, 4])
    np.testing.assert_allclose(q[:, 2], s5[:, 2] - 45 * s_, atol=2e-4)
    np.testing.assert_allclose(q[:, 3], s5[:, 3] + 45 * c, atol=2e-4)
    np.testing.assert_array_equal(np.asarray(st.agent_vel), 0.0)
    # the paper's seeded reset = gym-pusht's reset_to_state (position, then angle) absent contacts
    for seed in (100000, 100001, 100002):
        init = ref.reference_initial_state(seed)
        want = np.concatenate([init[:2], ref.reset_pose_after_reference_reset(init)])
        np.testing.assert_allclose(_s5(P.reset_from_seed(seed)), want, atol=2e-4)
    np.testing.assert_allclose(
        np.asarray(P.get_state5(P.reset_from_seeds([100000, 100001]))[1]), _s5(P.reset_from_seed(100001))
    )


def test_agent_follows_pd_law_and_untouched_block_stays(step1):
    s5 = np.array([80.0, 80.0, 350.0, 300.0, 0.7])  # agent far from the block, stays far
    rng = np.random.default_rng(1)
    actions = rng.uniform(20, 200, (15, 2))
    st = P.reset(s5)
    got = []
    for a in actions:
        st = step1(st, jnp.asarray(a, jnp.float32))
        got.append(_s5(st))
    got = np.stack(got)
    want, v_end = P.agent_pd_rollout_numpy(s5[:2], [0.0, 0.0], actions)
    np.testing.assert_allclose(got[:, :2], want, atol=2e-3)
    np.testing.assert_allclose(np.asarray(st.agent_vel), v_end, atol=2e-2)
    np.testing.assert_array_equal(got[:, 2:], np.broadcast_to(np.float32(s5[2:]), got[:, 2:].shape))
    # the closed-form PD inverse used for recorded data recovers the velocity
    v_rec = P.agent_velocity_from_frames(want[-2], want[-1], actions[-1])
    np.testing.assert_allclose(v_rec, v_end, atol=1e-6)


@pytest.mark.parametrize("direction", [+1, -1])
def test_push_moves_block_like_pymunk(step1, direction):
    # agent level with the bar (block frame y 0..30 -> world y 300..330 at angle 0), left or right of it
    x0 = 120.0 if direction > 0 else 380.0
    s5 = np.array([x0, 312.0, 250.0, 300.0, 0.0])
    actions = [[x0 + direction * 25.0 * (k + 1), 312.0] for k in range(8)]
    st = P.reset(s5)
    got = []
    for a in actions:
        st = step1(st, jnp.asarray(a, jnp.float32))
        got.append(_s5(st))
    got = np.stack(got)
    dx = got[-1, 2] - s5[2]
    assert direction * dx > 40.0, dx  # pushed the right way, by most of the agent's travel past contact
    assert got[0, 2] == pytest.approx(s5[2], abs=1e-4)  # not yet touched after the first action
    # the push acts at y 312, 33 px below the centre of gravity (y 345): torque r x F = 33 * F_x, so the
    # angle grows when pushed towards +x and falls towards -x
    assert direction * (got[-1, 4] - s5[4]) > 0.01
    want = _pymunk_rollout(s5, actions)
    np.testing.assert_allclose(got[:, :4], want[:, :4], atol=0.05)
    np.testing.assert_allclose(got[:, 4], want[:, 4], atol=1e-3)


def test_wall_pushes_block_back_like_pymunk(step1):
    # block's bar end 6 px into the right wall (inner face x = 504), angle 0: an edge flush with the wall
    s5 = np.array([100.0, 100.0, 504.0 - 60.0 + 6.0, 250.0, 0.0])
    actions = [[100.0, 100.0]] * 5
    st = P.reset(s5)
    got = []
    for a in actions:
        st = step1(st, jnp.asarray(a, jnp.float32))
        got.append(_s5(st))
    got = np.stack(got)
    hull = np.array([[-60, 0], [60, 0], [60, 30], [-60, 30], [-15, 120], [15, 120]], np.float64)
    c, s_ = np.cos(got[:, 4]), np.sin(got[:, 4])
    xs = got[:, None, 2] + c[:, None] * hull[None, :, 0] - s_[:, None] * hull[None, :, 1]
    pen = xs.max(1) - 504.0  # deepest hull vertex past the wall's inner face
    assert np.all(np.diff(pen) < 0) and -0.5 < pen[-1] < 1.0, pen  # chipmunk: 6 % of (pen - slop) per step
    assert np.all(np.abs(got[:, 4]) < 0.1)
    want = _pymunk_rollout(s5, actions)
    np.testing.assert_allclose(got[:, :4], want[:, :4], atol=0.05)
    np.testing.assert_allclose(got[:, 4], want[:, 4], atol=1e-3)


@pytest.fixture(scope="module")
def human_transitions():
    if not DATA.exists():
        pytest.fail(f"no human data at {DATA} (tests read ../shared/data beside the checkout)")
    import zarr

    g = zarr.open(str(DATA), mode="r")
    ends = np.asarray(g["meta/episode_ends"])
    n = int(ends[2])  # the first three episodes
    state = np.asarray(g["data/state"][:n]).astype(np.float64)
    action = np.asarray(g["data/action"][:n]).astype(np.float64)
    vel = np.zeros((n, 2))
    vel[1:] = P.agent_velocity_from_frames(state[:-1, :2], state[1:, :2], action[:-1])
    vel[np.concatenate([[0], ends[:2]])] = 0.0
    last = np.zeros(n, bool)
    last[ends[:3] - 1] = True
    disp = np.linalg.norm(state[1:, 2:4] - state[:-1, 2:4], axis=1)
    cand = np.flatnonzero(~last[:-1] & (disp > 2.0))  # transitions where the block is pushed > 2 px
    idx = cand[np.linspace(0, len(cand) - 1, N_BATCH).astype(int)]
    return state, action, vel, idx


def test_batched_step_equals_unbatched_and_one_step_fidelity(step1, stepv, phys, human_transitions):
    state, action, vel, idx = human_transitions
    s0 = jnp.asarray(state[idx], jnp.float32)
    v0 = jnp.asarray(vel[idx], jnp.float32)
    a = jnp.asarray(action[idx], jnp.float32)
    st = jax.vmap(phys.reset)(s0, v0)
    batched = np.asarray(P.get_state5(stepv(st, a)), np.float64)
    single = np.stack([_s5(step1(phys.reset(s0[i], v0[i]), a[i])) for i in range(N_BATCH)])
    np.testing.assert_allclose(batched, single, atol=1e-3)
    # one-step block error against the recorded pymunk state: the full replay (tools/pusht_fidelity.py)
    # measured a median of ~1e-4 px on moving transitions and p99 ~1e-3 px; bound with margin
    nxt = state[idx + 1]
    pos_err = np.linalg.norm(batched[:, 2:4] - nxt[:, 2:4], axis=1)
    ang_err = np.abs((batched[:, 4] - nxt[:, 4] + np.pi) % (2 * np.pi) - np.pi)
    moved = np.linalg.norm(nxt[:, 2:4] - state[idx, 2:4], axis=1)
    assert np.all(moved > 2.0)
    assert np.all(pos_err < 0.05), pos_err
    assert np.all(ang_err < 1e-3), ang_err
    np.testing.assert_allclose(batched[:, :2], nxt[:, :2], atol=2e-3)  # the agent is the PD law exactly
