"""Rotation conversions in pure ``jax.numpy`` (jit/vmap-able, any leading batch shape).

Conventions (the same as MuJoCo and as Diffusion Policy's pytorch3d-based ``RotationTransformer``):

* Rotation matrices act on column vectors: ``v_world = R @ v_body``; the columns of ``R`` are the body axes
  expressed in the world frame. Shape ``(..., 3, 3)``.
* Quaternions are ``(w, x, y, z)`` (scalar first, as MuJoCo's ``qpos``/``xquat``), unit norm, Hamilton product.
  :func:`matrix_to_quat` returns the representative with ``w >= 0``. (scipy uses ``(x, y, z, w)``.)
* Axis-angle is the rotation vector ``angle * unit_axis`` in radians, shape ``(..., 3)``, angle in ``[0, pi]``.
* 6D rotation (Zhou et al. 2019, as pytorch3d's ``matrix_to_rotation_6d``) is the first two ROWS of ``R``
  concatenated: ``rot6d = [R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2]]``, shape ``(..., 6)``.
  :func:`rot6d_to_matrix` recovers ``R`` by Gram-Schmidt on those two rows (third row = cross product), so any
  6-vector whose two halves are not parallel maps to a valid rotation.
"""

from __future__ import annotations

import jax.numpy as jnp

_EPS = 1e-12


def _safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm with a finite gradient at zero."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    safe = jnp.where(sq > _EPS, sq, 1.0)
    return jnp.where(sq > _EPS, jnp.sqrt(safe), 0.0)


def quat_normalize(q):
    """(..., 4) -> (..., 4) unit quaternion."""
    return q / jnp.maximum(_safe_norm(q, keepdims=True), _EPS)


def quat_multiply(q1, q2):
    """Hamilton product ``q1 * q2`` of (..., 4) wxyz quaternions (rotation q2 first, then q1)."""
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q):
    """(..., 4) inverse of a unit wxyz quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_to_matrix(q):
    """(..., 4) wxyz quaternion (normalised here) -> (..., 3, 3) rotation matrix."""
    w, x, y, z = jnp.moveaxis(quat_normalize(q), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(m):
    """(..., 3, 3) rotation matrix -> (..., 4) unit wxyz quaternion with ``w >= 0``.

    Shepperd's method: all four candidate solutions are computed and the best-conditioned one (largest
    denominator) is kept, so the result is accurate for every rotation, including 180-degree ones.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    diag = jnp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    # Candidate i is (4 q_i q_j)_j / (2 sqrt(4 q_i^2)) = q_j * sign(q_i).
    cands = jnp.stack(
        [
            jnp.stack([diag[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, diag[..., 1], m10 + m01, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, diag[..., 2], m21 + m12], axis=-1),
            jnp.stack([m10 - m01, m20 + m02, m21 + m12, diag[..., 3]], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4 components)
    best = jnp.argmax(diag, axis=-1)
    cand = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    denom = 2.0 * jnp.sqrt(jnp.maximum(jnp.take_along_axis(diag, best[..., None], axis=-1), _EPS))
    q = quat_normalize(cand / denom)
    return jnp.where(q[..., :1] < 0, -q, q)


def axis_angle_to_quat(v):
    """(..., 3) rotation vector (radians) -> (..., 4) wxyz quaternion."""
    angle = _safe_norm(v, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a -> 1/2 - a^2/48 for small a.
    small = angle < 1e-6
    scale = jnp.where(small, 0.5 - angle**2 / 48.0, jnp.sin(half) / jnp.where(small, 1.0, angle))
    return jnp.concatenate([jnp.cos(half), v * scale], axis=-1)


def quat_to_axis_angle(q):
    """(..., 4) wxyz quaternion -> (..., 3) rotation vector with angle in [0, pi]."""
    q = quat_normalize(q)
    q = jnp.where(q[..., :1] < 0, -q, q)
    xyz = q[..., 1:]
    s = _safe_norm(xyz, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    small = s < 1e-6
    # angle / sin(angle/2) -> 2 (1 + angle^2/24) for small angles, with w ~ 1.
    scale = jnp.where(small, 2.0 / jnp.maximum(q[..., :1], _EPS), angle / jnp.where(small, 1.0, s))
    return xyz * scale


def axis_angle_to_matrix(v):
    """(..., 3) rotation vector (radians) -> (..., 3, 3) rotation matrix."""
    return quat_to_matrix(axis_angle_to_quat(v))


def matrix_to_axis_angle(m):
    """(..., 3, 3) rotation matrix -> (..., 3) rotation vector with angle in [0, pi]."""
    return quat_to_axis_angle(matrix_to_quat(m))


def matrix_to_rot6d(m):
    """(..., 3, 3) -> (..., 6): the first two rows of the matrix, concatenated (pytorch3d's convention)."""
    return m[..., :2, :].reshape(m.shape[:-2] + (6,))


def rot6d_to_matrix(d6):
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two rows (inverse of :func:`matrix_to_rot6d`)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / jnp.maximum(_safe_norm(a1, keepdims=True), _EPS)
    a2 = a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / jnp.maximum(_safe_norm(a2, keepdims=True), _EPS)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-2)


def quat_to_rot6d(q):
    """(..., 4) wxyz -> (..., 6)."""
    return matrix_to_rot6d(quat_to_matrix(q))


def rot6d_to_quat(d6):
    """(..., 6) -> (..., 4) wxyz with ``w >= 0``."""
    return matrix_to_quat(rot6d_to_matrix(d6))


def rotation_about_z(yaw):
    """(...,) yaw in radians -> (..., 3, 3) rotation about the z axis."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack(
        [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)], -2
    )


def rotation_angle_between(m1, m2):
    """(..., 3, 3) x2 -> (...,) geodesic angle (radians) between two rotations (accurate near zero)."""
    return _safe_norm(matrix_to_axis_angle(jnp.swapaxes(m1, -1, -2) @ m2))


def quat_to_yaw(q):
    """(..., 4) wxyz -> (...,) yaw (rotation about world z of the body x axis), radians in (-pi, pi]."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
