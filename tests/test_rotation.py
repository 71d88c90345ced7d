"""dp_jax.rotation against scipy (float64) references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dp_jax import rotation

N = 500


@pytest.fixture(scope="module")
def rots():
    r = Rotation.random(N, random_state=0)
    # Add the hard cases: identity, 180-degree turns about each axis and a diagonal, near-identity.
    extra = Rotation.from_rotvec(
        np.array(
            [
                [0, 0, 0],
                [np.pi, 0, 0],
                [0, np.pi, 0],
                [0, 0, np.pi],
                [np.pi / np.sqrt(3)] * 3,
                [1e-7, 0, 0],
                [0, 1e-4, 2e-4],
            ]
        )
    )
    return Rotation.concatenate([r, extra])


def wxyz(r):
    q = r.as_quat()  # scipy: xyzw
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    return np.where(q[:, :1] < 0, -q, q)


def test_quat_to_matrix_matches_scipy(rots):
    np.testing.assert_allclose(rotation.quat_to_matrix(jnp.asarray(wxyz(rots))), rots.as_matrix(), atol=1e-6)


def test_matrix_to_quat_matches_scipy_with_w_nonnegative(rots):
    q = np.asarray(rotation.matrix_to_quat(jnp.asarray(rots.as_matrix(), jnp.float32)))
    ref = wxyz(rots)
    assert np.all(q[:, 0] >= 0)
    # 180-degree rotations have w = 0 and a sign ambiguity: compare up to sign.
    err = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))
    assert err.max() < 2e-6


def test_axis_angle_round_trips_and_matches_scipy(rots):
    rotvec = rots.as_rotvec()
    m = rotation.axis_angle_to_matrix(jnp.asarray(rotvec, jnp.float32))
    np.testing.assert_allclose(m, rots.as_matrix(), atol=2e-6)
    back = np.asarray(rotation.matrix_to_axis_angle(jnp.asarray(rots.as_matrix(), jnp.float32)))
    angle = np.linalg.norm(rotvec, axis=1)
    ok = angle < np.pi - 1e-3  # at exactly pi, v and -v are the same rotation
    np.testing.assert_allclose(back[ok], rotvec[ok], atol=2e-5)
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), rots.as_matrix(), atol=2e-5)


def test_rot6d_is_first_two_rows_and_round_trips(rots):
    m = jnp.asarray(rots.as_matrix(), jnp.float32)
    d6 = rotation.matrix_to_rot6d(m)
    np.testing.assert_array_equal(d6[:, :3], m[:, 0, :])
    np.testing.assert_array_equal(d6[:, 3:], m[:, 1, :])
    np.testing.assert_allclose(rotation.rot6d_to_matrix(d6), m, atol=1e-6)
    q = jnp.asarray(wxyz(rots), jnp.float32)
    q_back = np.asarray(rotation.rot6d_to_quat(rotation.quat_to_rot6d(q)))
    err = np.minimum(np.abs(q_back - np.asarray(q)).max(1), np.abs(q_back + np.asarray(q)).max(1))
    assert err.max() < 2e-6


def test_rot6d_gram_schmidt_gives_nearest_valid_rotation():
    rng = np.random.default_rng(0)
    r = Rotation.random(64, random_state=1).as_matrix()
    noisy = r[:, :2, :] * rng.uniform(0.5, 2.0, (64, 2, 1)) + 0.01 * rng.normal(size=(64, 2, 3))
    m = np.asarray(rotation.rot6d_to_matrix(jnp.asarray(noisy.reshape(64, 6), jnp.float32)), np.float64)
    np.testing.assert_allclose(m @ np.swapaxes(m, 1, 2), np.broadcast_to(np.eye(3), (64, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-5)
    # The first row keeps the first input row's direction (Gram-Schmidt, as pytorch3d).
    a1 = noisy[:, 0] / np.linalg.norm(noisy[:, 0], axis=1, keepdims=True)
    np.testing.assert_allclose(m[:, 0], a1, atol=1e-6)
    assert np.degrees(np.asarray(rotation.rotation_angle_between(jnp.asarray(m), jnp.asarray(r)))).max() < 3.0


def test_quat_multiply_composes_like_matrices(rots):
    a, b = rots[: N // 2], rots[N // 2 : N]
    qa, qb = jnp.asarray(wxyz(a), jnp.float32), jnp.asarray(wxyz(b), jnp.float32)
    np.testing.assert_allclose(
        rotation.quat_to_matrix(rotation.quat_multiply(qa, qb)), (a * b).as_matrix(), atol=2e-6
    )
    ident = rotation.quat_multiply(qa, rotation.quat_conjugate(qa))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (len(qa), 1)), atol=1e-6)


def test_yaw_and_angle_between():
    yaw = jnp.linspace(-3.1, 3.1, 13)
    q = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
    np.testing.assert_allclose(rotation.quat_to_yaw(q), yaw, atol=1e-6)
    np.testing.assert_allclose(rotation.rotation_about_z(yaw), rotation.quat_to_matrix(q), atol=1e-6)
    small = rotation.rotation_angle_between(
        rotation.rotation_about_z(jnp.float32(0.0)), rotation.rotation_about_z(jnp.float32(1e-3))
    )
    np.testing.assert_allclose(small, 1e-3, rtol=1e-3)


def test_jit_vmap_and_finite_gradients():
    v = jax.random.normal(jax.random.PRNGKey(0), (8, 3))
    f = jax.jit(jax.vmap(lambda x: rotation.matrix_to_rot6d(rotation.axis_angle_to_matrix(x))))
    assert f(v).shape == (8, 6)
    g = jax.grad(lambda x: rotation.rot6d_to_matrix(rotation.quat_to_rot6d(rotation.axis_angle_to_quat(x))).sum())
    assert np.all(np.isfinite(g(jnp.zeros(3)))) and np.all(np.isfinite(g(jnp.array([0.3, -0.2, 0.1]))))
