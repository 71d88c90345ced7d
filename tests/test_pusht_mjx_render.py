"""Tests for envs/pusht_mjx/coverage.py (exact goal coverage) and envs/pusht_mjx/render.py (pure-JAX renderer of
gym-pusht's 96x96 observation), against shapely, an independent float64 clipper, gym-pusht, pygame and the
human dataset's images."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.pusht_mjx import render as R
from envs.pusht_mjx.coverage import (
    GOAL_POSE,
    TEE_POLYGONS_LOCAL,
    block_polygons,
    coverage,
    reward,
    success,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"

coverage_jit = jax.jit(coverage)


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def _world(pose):
    return np.einsum("ij,skj->ski", _rot(pose[2]), TEE_POLYGONS_LOCAL) + np.asarray(pose[:2])


def _near_goal_poses(n, seed):
    rng = np.random.default_rng(seed)
    poses = np.stack([rng.uniform(170, 340, n), rng.uniform(170, 340, n), rng.uniform(-np.pi, np.pi, n)], -1)
    k = n // 4  # a quarter close to the goal pose, where coverage is high
    poses[:k] = GOAL_POSE + rng.normal(0, [6, 6, 0.08], (k, 3))
    return poses


def _inside_poses(n, seed):
    """Random (agent, block pose) with every block vertex inside the walls' span (as physics keeps it)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        s = np.array([*rng.uniform(10, 500, 2), *rng.uniform(40, 470, 2), rng.uniform(-np.pi, np.pi)])
        v = _world(s[2:])
        if v.min() >= 8 and v.max() <= 503:
            out.append(s)
    return np.array(out)


@pytest.fixture(scope="module")
def gym_env():
    import gym_pusht  # noqa: F401

    from envs.pusht_reference import make_env

    env = make_env("image")
    env.reset(seed=0)
    yield env
    env.close()


# ----------------------------------------------------------------------------------------------------------------
# Coverage
# ----------------------------------------------------------------------------------------------------------------
def test_block_polygons_match_pymunk(gym_env):
    from envs.pusht_reference import set_exact_state

    pose = np.array([211.3, 287.9, 2.1])
    set_exact_state(gym_env, np.array([100.0, 100.0, *pose]))
    ours = np.asarray(block_polygons(jnp.asarray(pose, jnp.float32)))
    assert ours.shape == (2, 4, 2)
    # pymunk keeps a body's shapes in a set: pair them with ours by centroid, not by position in the set.
    theirs = [
        np.array([gym_env.block.local_to_world(v) for v in shape.get_vertices()]) for shape in gym_env.block.shapes
    ]
    theirs.sort(key=lambda poly: tuple(poly.mean(0).round(3)))
    ours_sorted = sorted(ours, key=lambda poly: tuple(poly.mean(0).round(3)))
    assert len(theirs) == 2
    for mine, ref in zip(ours_sorted, theirs):
        np.testing.assert_allclose(np.sort(mine, 0), np.sort(ref, 0), atol=1e-3)
    # The goal: gym-pusht's goal body at (256, 256, pi/4) (body origin, like a block pose).
    goal_body = gym_env.get_goal_pose_body(gym_env.goal_pose)
    np.testing.assert_allclose(gym_env.goal_pose, GOAL_POSE)
    theirs = [
        np.array([goal_body.local_to_world(v) for v in shape.get_vertices()]) for shape in gym_env.block.shapes
    ]
    theirs.sort(key=lambda poly: tuple(poly.mean(0).round(3)))
    for mine, ref in zip(sorted(_world(GOAL_POSE), key=lambda poly: tuple(poly.mean(0).round(3))), theirs):
        np.testing.assert_allclose(np.sort(mine, 0), np.sort(ref, 0), atol=1e-9)


def test_coverage_matches_shapely():
    import shapely.geometry as sg

    poses = _near_goal_poses(300, seed=1)
    goal = sg.MultiPolygon([sg.Polygon(p) for p in _world(GOAL_POSE)])
    ref = np.array([goal.intersection(sg.MultiPolygon(list(map(sg.Polygon, _world(q))))).area for q in poses])
    ref /= goal.area
    ours = np.asarray(coverage_jit(jnp.asarray(poses, jnp.float32)))
    assert ref.min() == 0.0 and ref.max() > 0.9  # the sample spans the range
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def _clip_np(subject, clip):
    """Textbook Sutherland-Hodgman, float64, counter-clockwise (positive shoelace) convex clip polygon."""
    out = list(map(tuple, subject))
    for i in range(len(clip)):
        a, b = np.asarray(clip[i - 1]), np.asarray(clip[i])
        inp, out = out, []
        if not inp:
            break

        def side(p, a=a, b=b):
            return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

        for j in range(len(inp)):
            cur, prev = np.asarray(inp[j]), np.asarray(inp[j - 1])
            sc, sp = side(cur), side(prev)
            if sc >= 0:
                if sp < 0:
                    out.append(tuple(prev + (cur - prev) * sp / (sp - sc)))
                out.append(tuple(cur))
            elif sp >= 0:
                out.append(tuple(prev + (cur - prev) * sp / (sp - sc)))
    return np.array(out).reshape(-1, 2)


def _area_np(p):
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _ccw(p):
    x, y = p[:, 0], p[:, 1]
    return p if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0 else p[::-1]


def test_coverage_matches_independent_numpy_clipper():
    poses = _near_goal_poses(200, seed=2)
    goal = [_ccw(p) for p in _world(GOAL_POSE)]
    ref = np.array([sum(_area_np(_clip_np(b, g)) for b in _world(q) for g in goal) / 6300.0 for q in poses])
    ours = np.asarray(coverage_jit(jnp.asarray(poses, jnp.float32)))
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_coverage_matches_gym_pusht_step_info(gym_env):
    from envs.pusht_reference import get_state, set_exact_state

    rng = np.random.default_rng(3)
    covs = []
    for k in range(6):
        pose = GOAL_POSE + rng.normal(0, [15, 15, 0.3]) if k < 4 else rng.uniform([150, 150, -3], [350, 350, 3])
        set_exact_state(gym_env, np.array([60.0, 60.0, *pose]))
        np.testing.assert_allclose(
            float(coverage_jit(jnp.asarray(pose, jnp.float32))), gym_env._get_coverage(), atol=1e-5
        )
        _, rew, term, _, info = gym_env.step(np.array([70.0, 60.0]))  # far from the block: it does not move
        cov = float(coverage_jit(jnp.asarray(get_state(gym_env)[2:], jnp.float32)))
        np.testing.assert_allclose(cov, info["coverage"], atol=1e-5)
        np.testing.assert_allclose(float(reward(cov)), rew, atol=2e-5)
        assert bool(success(cov)) == bool(term) == bool(info["is_success"])
        covs.append(cov)
    assert max(covs) > 0.5 and min(covs) < 0.5


def test_coverage_api_reward_success():
    # Goal pose (also one turn later) covers the goal exactly; far away covers nothing; batch shape (2, 4).
    special = [GOAL_POSE, GOAL_POSE + [0, 0, 2 * np.pi], [60.0, 60.0, 0.3], [256.0, 256.0, np.pi / 4 + np.pi]]
    b = jnp.asarray(np.stack([special, _near_goal_poses(4, seed=4)]), jnp.float32)
    cov = np.asarray(coverage_jit(b))
    assert cov.shape == (2, 4)
    np.testing.assert_allclose(cov[0, :3], [1.0, 1.0, 0.0], atol=2e-6)
    assert 0.0 < cov[0, 3] < 0.6
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(coverage))(b)), cov, atol=1e-6)  # vmap == batched
    assert jax.eval_shape(coverage, b[1, 0]).shape == ()
    # Reward and success thresholds (gym-pusht: clip(cov / 0.95, 0, 1), cov > 0.95).
    c = jnp.asarray([0.0, 0.475, 0.95, 0.9501, 1.0])
    np.testing.assert_allclose(np.asarray(reward(c)), [0.0, 0.5, 1.0, 1.0, 1.0], atol=1e-6)
    assert np.asarray(success(c)).tolist() == [False, False, False, True, True]


# ----------------------------------------------------------------------------------------------------------------
# Rasteriser primitives vs pygame (pixel-exact)
# ----------------------------------------------------------------------------------------------------------------
N = 80


def _pygame_mask(draw):
    import pygame

    surf = pygame.Surface((N, N))
    surf.fill((0, 0, 0))
    draw(surf)
    return np.transpose(pygame.surfarray.pixels3d(surf)[:, :, 0], (1, 0)) > 0


_px = jnp.arange(N, dtype=jnp.int32)
_poly_jit = jax.jit(lambda v: R._mask([R._fill_convex(v, _px)], _px))
_line_jit = jax.jit(lambda a, b: R._mask([R._thick_line4(a, b, _px)], _px))
_disc_jit = jax.jit(lambda c, r: R._mask([R._disc(c, r, _px)], _px), static_argnums=1)


def test_primitives_match_pygame():
    import pygame

    rng = np.random.default_rng(5)
    white = (255, 255, 255)
    for t in range(60):
        c = rng.uniform(20, 60, 2)
        w, h = rng.uniform(2, 30, 2)
        quad = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2 @ _rot(rng.uniform(0, 2 * np.pi)).T + c
        pts = [(round(x), round(y)) for x, y in quad]
        ref = _pygame_mask(lambda s, pts=pts: pygame.draw.polygon(s, white, [*pts, pts[0]]))
        np.testing.assert_array_equal(np.asarray(_poly_jit(jnp.asarray(pts, jnp.int32))), ref)

        p1 = tuple(int(v) for v in rng.integers(15, 65, 2))
        p2 = tuple(int(v) for v in rng.integers(15, 65, 2)) if t % 6 else (p1[0] + t % 4, p1[1] - t % 3)
        ref = _pygame_mask(lambda s, p1=p1, p2=p2: pygame.draw.lines(s, white, False, [p1, p2], 4))
        np.testing.assert_array_equal(np.asarray(_line_jit(jnp.asarray(p1), jnp.asarray(p2))), ref)
    for r in (2, 11, 15):
        ref = _pygame_mask(lambda s, r=r: pygame.draw.circle(s, white, (37, 41), r, 0))
        np.testing.assert_array_equal(np.asarray(_disc_jit(jnp.asarray([37, 41]), r)), ref)


def test_label_map_matches_pygame_surface(gym_env):
    import pygame

    from envs.pusht_reference import set_exact_state

    states = list(_inside_poses(4, seed=6))
    states.append(np.array([256.0, 300.0, 256.0, 290.0, 0.0]))  # agent drawn over the block
    states.append(np.array([5.0, 250.0, 400.0, 120.0, 1.0]))  # agent under the wall
    states.append(np.array([300.0, 200.0, *GOAL_POSE]))  # block exactly on the goal
    labels_jit = jax.jit(R.render_labels_512)
    for s in states:
        set_exact_state(gym_env, s)
        surf = np.transpose(np.array(pygame.surfarray.pixels3d(gym_env._draw())), (1, 0, 2))
        ours = R.PALETTE[np.asarray(labels_jit(s[:2], s[2:]))]
        np.testing.assert_array_equal(ours, surf)


# ----------------------------------------------------------------------------------------------------------------
# 96x96 observation
# ----------------------------------------------------------------------------------------------------------------
def _render(states, **kw):
    states = np.asarray(states, np.float32)
    return np.asarray(R.render_pusht_batch(jnp.asarray(states[:, :2]), jnp.asarray(states[:, 2:]), **kw))


def test_render_matches_gym_pusht_observation(gym_env):
    from envs.pusht_reference import get_image_obs, set_exact_state

    states = _inside_poses(20, seed=7)
    ref = []
    for s in states:
        set_exact_state(gym_env, s)
        ref.append(get_image_obs(gym_env)[0])
    ref = np.array(ref)
    ours = _render(states)
    assert ours.shape == (20, 96, 96, 3) and ours.dtype == np.uint8
    mae = np.abs(ours.astype(np.float64) - ref).mean()
    assert mae < 0.01, mae  # measured 0.0 (bit-exact) on these states
    # Also at another observation size (same cv2 INTER_LINEAR path).
    import cv2
    import pygame

    set_exact_state(gym_env, states[0])
    surf = np.transpose(np.array(pygame.surfarray.pixels3d(gym_env._draw())), (1, 0, 2))
    ours64 = _render(states[:1], size=64)[0]
    assert np.abs(ours64.astype(np.float64) - cv2.resize(surf, (64, 64))).mean() < 0.01


def test_render_matches_dataset_images():
    if not DATA.exists():
        pytest.fail(f"human Push-T data not found at {DATA} (tests read ../shared/data beside the checkout)")
    import zarr

    root = zarr.open(str(DATA), mode="r")
    n = root["data/state"].shape[0]
    idx = np.sort(np.random.default_rng(8).choice(n, 20, replace=False))
    states = np.stack([root["data/state"][int(i)] for i in idx])
    imgs = np.stack([root["data/img"][int(i)] for i in idx])
    ours = _render(states).astype(np.float64)
    mae = np.abs(ours - imgs).mean()
    assert mae < 0.12, mae  # measured 0.079 on 40 frames (gym-pusht's own render: the same, bit for bit)


def test_render_windowed_vmap_loop_and_extremes():
    rng = np.random.default_rng(9)
    states = list(_inside_poses(6, seed=10))
    # Extreme placements for the windows: block against each wall in several orientations, agent at the corners.
    for k in range(6):
        ang = k * np.pi / 3 + 0.2
        for corner in ([8.0, 8.0], [503.0, 503.0]):
            v = _world(np.array([0.0, 0.0, ang]))
            off = np.array(corner) - (v.reshape(-1, 2).min(0) if corner[0] < 100 else v.reshape(-1, 2).max(0))
            states.append(np.array([*rng.choice([0.0, 511.0], 2), *off, ang]))
    states = np.array(states, np.float32)
    win = _render(states)
    full = _render(states, windowed=False)
    np.testing.assert_array_equal(win, full)
    single = jax.jit(R.render_pusht)
    for s, img in zip(states[:3], win[:3]):
        out = np.asarray(single(s[:2], s[2:]))
        assert out.shape == (96, 96, 3) and out.dtype == np.uint8
        np.testing.assert_array_equal(out, img)
    # The renders differ between states (not a constant image) and show the block's colours.
    assert (win[0] != win[1]).any()
    assert (np.all(win == R.PALETTE[R.FILL], axis=-1)).any()
