"""Exact Push-T goal coverage in JAX: area(goal ∩ block) / area(goal), jit- and vmap-able.

Geometry, as gym-pusht 0.1.8 builds it (``PushTEnv.add_tee(space, position, angle, scale=30, length=4)``):
the T is one pymunk body with two box shapes, in the body frame (pixels, y down)

* bar  ``[(-60, 30), (60, 30), (60, 0), (-60, 0)]``   -> x -60..60, y 0..30   (area 3600)
* stem ``[(-15, 30), (-15, 120), (15, 120), (15, 30)]`` -> x -15..15, y 30..120 (area 2700)

and a pose (x, y, angle) maps a body-frame point v to ``R(angle) @ v + (x, y)`` (pymunk ``body.local_to_world``;
``body.position`` is the body-frame origin, not the centre of gravity (0, 45)). The goal is the same two boxes
on a fresh body (``get_goal_pose_body``, centre of gravity at its origin) with position (256, 256) and angle
pi/4, so the goal pose (256, 256, pi/4) is the pose of the goal T's body-frame origin, exactly like a block pose.
gym-pusht's ``_get_coverage`` is ``shapely: area(goal ∩ block) / area(goal)`` on those polygons;
``reward = clip(coverage / 0.95, 0, 1)`` and ``is_success = terminated = coverage > 0.95``.

Method: the block is expressed in the goal's body frame, where the goal's two boxes are axis-aligned; each of the
2 x 2 (block box, goal box) pairs is clipped by Sutherland-Hodgman against the goal box's 4 half-planes and
measured with the shoelace formula. The clipper keeps a fixed-size buffer: each stage emits two points per input
edge (the start vertex, or its projection onto the clip line if outside; then the edge's crossing point, or a
duplicate), so a 4-gon grows to 64 points after 4 stages. Outside runs become collinear back-and-forth paths on
the clip line, which add no shoelace area, so the area is exact (and continuous, also for coincident edges as at
the goal pose itself). The two boxes of one T do not overlap, so the areas of the pairs simply add.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "GOAL_POSE",
    "SUCCESS_THRESHOLD",
    "TEE_AREA",
    "TEE_BOXES_LOCAL",
    "TEE_POLYGONS_LOCAL",
    "block_polygons",
    "coverage",
    "goal_polygons",
    "reward",
    "success",
]

# Axis-aligned boxes of the T in its body frame: (xmin, xmax, ymin, ymax) of the bar and the stem.
TEE_BOXES_LOCAL: np.ndarray = np.array([[-60.0, 60.0, 0.0, 30.0], [-15.0, 15.0, 30.0, 120.0]])
TEE_BOXES_LOCAL.setflags(write=False)

# gym-pusht's vertex lists (add_tee's vertices1, vertices2), in its order: (2, 4, 2).
TEE_POLYGONS_LOCAL: np.ndarray = np.array(
    [
        [(-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0)],
        [(-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0)],
    ]
)
TEE_POLYGONS_LOCAL.setflags(write=False)

TEE_AREA: float = 120.0 * 30.0 + 30.0 * 90.0  # 6300 px^2

GOAL_POSE: np.ndarray = np.array([256.0, 256.0, np.pi / 4])  # gym-pusht's PushTEnv._setup goal_pose
GOAL_POSE.setflags(write=False)

SUCCESS_THRESHOLD: float = 0.95


def _rot(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def block_polygons(pose) -> jax.Array:
    """(..., 3) pose (x, y, angle) -> (..., 2, 4, 2) world vertices (pixels) of the bar and the stem, in gym-pusht's
    vertex order (``body.local_to_world`` of add_tee's vertices)."""
    pose = jnp.asarray(pose)
    R = _rot(pose[..., 2])  # (..., 2, 2)
    local = jnp.asarray(TEE_POLYGONS_LOCAL, dtype=R.dtype)
    return jnp.einsum("...ij,skj->...ski", R, local) + pose[..., None, None, :2]


def goal_polygons() -> jax.Array:
    """(2, 4, 2) world vertices of the goal T."""
    return block_polygons(jnp.asarray(GOAL_POSE, dtype=jnp.float32))


def _clip_halfplane(pts, axis: int, bound: float, keep_greater: bool):
    """Sutherland-Hodgman against {p[axis] >= bound} (keep_greater) or {p[axis] <= bound}; (N, 2) -> (2N, 2)."""
    d = pts[:, axis] - bound
    if not keep_greater:
        d = -d
    nxt = jnp.roll(pts, -1, axis=0)
    dn = jnp.roll(d, -1)
    inside = d >= 0
    proj = pts.at[:, axis].set(bound)
    start = jnp.where(inside[:, None], pts, proj)
    crosses = (d >= 0) != (dn >= 0)
    denom = jnp.where(crosses, d - dn, 1.0)
    t = jnp.where(crosses, d / denom, 0.0)
    cross_pt = pts + t[:, None] * (nxt - pts)
    cross_pt = cross_pt.at[:, axis].set(jnp.where(crosses, bound, cross_pt[:, axis]))
    second = jnp.where(crosses[:, None], cross_pt, start)
    return jnp.stack([start, second], axis=1).reshape(-1, 2)


def _shoelace(pts):
    nxt = jnp.roll(pts, -1, axis=0)
    return 0.5 * jnp.sum(pts[:, 0] * nxt[:, 1] - pts[:, 1] * nxt[:, 0])


def _box_corners(box):
    x0, x1, y0, y1 = box
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])  # positive shoelace orientation


def _coverage_single(block_pose):
    dtype = block_pose.dtype
    goal = jnp.asarray(GOAL_POSE, dtype=dtype)
    # The block in the goal's body frame: v_goal = R(-tg) (R(tb) v + pb - pg).
    rel_angle = block_pose[2] - goal[2]
    rel_pos = _rot(-goal[2]) @ (block_pose[:2] - goal[:2])
    R = _rot(rel_angle)
    area = jnp.zeros((), dtype)
    for sub in TEE_BOXES_LOCAL:
        pts0 = jnp.asarray(_box_corners(sub), dtype) @ R.T + rel_pos
        for clip in TEE_BOXES_LOCAL:
            x0, x1, y0, y1 = (float(v) for v in clip)
            pts = _clip_halfplane(pts0, 0, x0, True)
            pts = _clip_halfplane(pts, 0, x1, False)
            pts = _clip_halfplane(pts, 1, y0, True)
            pts = _clip_halfplane(pts, 1, y1, False)
            area = area + _shoelace(pts)
    return area / TEE_AREA


def coverage(block_pose) -> jax.Array:
    """(..., 3) block pose (x, y, angle) -> (...) exact area(goal ∩ block) / area(goal), gym-pusht's info["coverage"].

    Works in the input's float dtype (float32 unless x64 is on: ~1e-6 absolute error in float32)."""
    block_pose = jnp.asarray(block_pose)
    if not jnp.issubdtype(block_pose.dtype, jnp.floating):
        block_pose = block_pose.astype(jnp.float32)
    batch = block_pose.shape[:-1]
    flat = block_pose.reshape(-1, 3)
    out = jax.vmap(_coverage_single)(flat)
    return out.reshape(batch)


def reward(cov) -> jax.Array:
    """gym-pusht's step reward: clip(coverage / 0.95, 0, 1)."""
    return jnp.clip(jnp.asarray(cov) / SUCCESS_THRESHOLD, 0.0, 1.0)


def success(cov) -> jax.Array:
    """gym-pusht's is_success / terminated: coverage > 0.95."""
    return jnp.asarray(cov) > SUCCESS_THRESHOLD
