"""A pure-JAX orthographic ray caster for MJX scenes: rollout videos of Lift without OpenGL, jit- and vmap-able.

MuJoCo's own renderer needs an OpenGL context (EGL/OSMesa), which a CPU machine or CI often lacks. The Lift scene
is made of spheres, capsules, boxes and one plane, so every pixel's orthographic ray is intersected with every
geom in closed form and the nearest hit wins:

* plane (the table, z = 0 in its frame): ``t = -o_z / d_z`` inside its half-extents, with a 10 cm checkerboard;
* sphere: the smaller root of ``|o + t d - c|^2 = r^2``;
* capsule (and cylinder, drawn as a capsule): the closest approach of the ray to the axis segment; a hit if it
  is within the radius, at ``t`` of that approach minus ``sqrt(r^2 - dist^2)`` (exact for spheres and for rays
  perpendicular to the axis, a close approximation otherwise);
* box: the slab test in the box frame.

Colour = geom rgba x (0.35 + 0.65 |n . l|) with a fixed directional light; the background is a light grey.
Geometry comes from ``mjx.Data.geom_xpos`` / ``geom_xmat`` (world frame, metres); only static model tables
(type, size, rgba) are read from the ``mujoco.MjModel``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

PLANE, SPHERE, CAPSULE, CYLINDER, BOX = 0, 2, 3, 5, 6
BACKGROUND = (0.93, 0.93, 0.95)


@dataclasses.dataclass(frozen=True)
class Camera:
    """An orthographic view: looks along -(direction from target to the eye), ``extent`` metres tall.

    azimuth: degrees around +z from +x (0: the eye on the +x side). elevation: degrees above the horizon.
    """

    target: tuple[float, float, float] = (0.35, 0.0, 0.3)
    azimuth: float = 60.0
    elevation: float = 20.0
    extent: float = 1.1
    width: int = 160
    height: int = 120

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins (H, W, 3) on a plane 5 m in front of the target and the shared unit direction (3,)."""
        az, el = np.deg2rad(self.azimuth), np.deg2rad(self.elevation)
        to_eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        right = np.cross(np.array([0.0, 0.0, 1.0]), to_eye)
        right /= np.linalg.norm(right)
        up = np.cross(to_eye, right)
        pixel = self.extent / self.height  # metres per pixel
        u = (np.arange(self.width) - (self.width - 1) / 2) * pixel
        v = ((self.height - 1) / 2 - np.arange(self.height)) * pixel  # row 0 at the top
        origins = np.asarray(self.target) + 5.0 * to_eye + u[None, :, None] * right + v[:, None, None] * up
        return origins, -to_eye

    def project(self, point) -> tuple[float, float]:
        """(row, col) pixel coordinates of a world point (3,), for tests and overlays."""
        az, el = np.deg2rad(self.azimuth), np.deg2rad(self.elevation)
        to_eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        right = np.cross(np.array([0.0, 0.0, 1.0]), to_eye)
        right /= np.linalg.norm(right)
        up = np.cross(to_eye, right)
        rel = np.asarray(point, np.float64) - np.asarray(self.target)
        pixel = self.extent / self.height
        return (self.height - 1) / 2 - rel @ up / pixel, rel @ right / pixel + (self.width - 1) / 2


def _hit_sphere(o, d, center, radius):
    oc = o - center
    b = oc @ d
    disc = b * b - (oc @ oc - radius * radius)
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    normal = (o + t * d - center) / radius
    return jnp.where(disc >= 0.0, t, jnp.inf), normal


def _hit_capsule(o, d, center, axis, radius, half_length):
    # Closest approach between the ray o + t d and the segment center + s axis, |s| <= half_length (|d| = |axis| = 1).
    w = o - center
    b = d @ axis
    denom = jnp.maximum(1.0 - b * b, 1e-9)
    s = jnp.clip((w @ axis - b * (w @ d)) / denom, -half_length, half_length)
    t_close = (center + s * axis - o) @ d
    p = o + t_close * d
    q = center + s * axis
    dist2 = jnp.sum((p - q) ** 2)
    t = t_close - jnp.sqrt(jnp.maximum(radius * radius - dist2, 0.0))
    normal = o + t * d - q
    normal = normal / jnp.maximum(jnp.linalg.norm(normal), 1e-9)
    return jnp.where(dist2 <= radius * radius, t, jnp.inf), normal


def _hit_box(o, d, center, rot, half):
    o_l, d_l = rot.T @ (o - center), rot.T @ d
    safe = jnp.where(jnp.abs(d_l) < 1e-9, 1e-9, d_l)
    t1, t2 = (-half - o_l) / safe, (half - o_l) / safe
    t_near, t_far = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    t_in, t_out = jnp.max(t_near), jnp.min(t_far)
    axis = jnp.argmax(t_near)
    normal = rot[:, axis] * -jnp.sign(d_l[axis])
    return jnp.where((t_in <= t_out) & (t_out > 0.0), t_in, jnp.inf), normal


def _hit_plane(o, d, center, rot, half):
    o_l, d_l = rot.T @ (o - center), rot.T @ d
    t = -o_l[2] / jnp.where(jnp.abs(d_l[2]) < 1e-9, 1e-9, d_l[2])
    p = o_l + t * d_l
    inside = (jnp.abs(p[0]) <= half[0]) & (jnp.abs(p[1]) <= half[1]) & (t > 0.0)
    checker = (jnp.floor(p[0] / 0.1) + jnp.floor(p[1] / 0.1)) % 2
    return jnp.where(inside, t, jnp.inf), rot[:, 2], 0.92 + 0.08 * checker


def make_renderer(mj_model, camera: Camera = Camera()):
    """Returns ``render(data) -> (H, W, 3) uint8`` for MJX data of ``mj_model`` (any geom of the types above)."""
    types = np.asarray(mj_model.geom_type)
    unsupported = sorted(set(types.tolist()) - {PLANE, SPHERE, CAPSULE, CYLINDER, BOX})
    if unsupported:
        raise ValueError(f"make_renderer: geom types {unsupported} are not supported (plane/sphere/capsule/box)")
    sizes = np.asarray(mj_model.geom_size, np.float32)
    rgb = np.asarray(mj_model.geom_rgba[:, :3], np.float32)
    origins, direction = camera.rays()
    origins = jnp.asarray(origins.reshape(-1, 3), jnp.float32)
    direction = jnp.asarray(direction, jnp.float32)
    light = jnp.asarray([0.3, 0.5, 0.8], jnp.float32) / np.linalg.norm([0.3, 0.5, 0.8])

    def shade_ray(o, xpos, xmat):
        ts, colours = [], []
        for g, kind in enumerate(types):
            c, rot, size = xpos[g], xmat[g], sizes[g]
            tint = 1.0
            if kind == PLANE:
                t, n, tint = _hit_plane(o, direction, c, rot, size)
            elif kind == SPHERE:
                t, n = _hit_sphere(o, direction, c, size[0])
            elif kind in (CAPSULE, CYLINDER):
                t, n = _hit_capsule(o, direction, c, rot[:, 2], size[0], size[1])
            else:
                t, n = _hit_box(o, direction, c, rot, size)
            ts.append(t)
            colours.append(jnp.asarray(rgb[g]) * tint * (0.35 + 0.65 * jnp.abs(n @ light)))
        ts = jnp.stack(ts)
        nearest = jnp.argmin(ts)
        return jnp.where(jnp.isfinite(ts[nearest]), jnp.stack(colours)[nearest], jnp.asarray(BACKGROUND))

    def render(data) -> jax.Array:
        xmat = data.geom_xmat.reshape(-1, 3, 3)
        image = jax.vmap(shade_ray, in_axes=(0, None, None))(origins, data.geom_xpos, xmat)
        return jnp.round(jnp.clip(image, 0.0, 1.0) * 255).astype(jnp.uint8).reshape(camera.height, camera.width, 3)

    return render
