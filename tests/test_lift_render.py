"""The JAX ray caster (envs/lift_mjx/render.py): silhouette areas against closed forms, occlusion, the Lift scene."""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import dp_jax
from envs.lift_mjx.render import BACKGROUND, Camera, make_renderer

# Looking along -x at the origin, 1 m tall on 100 rows: 1 cm pixels.
FRONT = Camera(target=(0.0, 0.0, 0.0), azimuth=0.0, elevation=0.0, extent=1.0, width=100, height=100)
PIXEL_AREA = 0.01**2


def render_scene(geoms: str, camera: Camera = FRONT) -> np.ndarray:
    model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{geoms}</worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(
        model, data
    )  # MJX cannot step a model without degrees of freedom; the renderer reads poses only
    render = make_renderer(model, camera)
    draw = jax.jit(lambda xpos, xmat: render(types.SimpleNamespace(geom_xpos=xpos, geom_xmat=xmat)))
    return np.asarray(draw(jnp.asarray(data.geom_xpos), jnp.asarray(data.geom_xmat)))


def covered(image: np.ndarray) -> np.ndarray:
    return np.any(image != np.round(np.asarray(BACKGROUND) * 255).astype(np.uint8), axis=-1)


def test_sphere_silhouette_is_a_disc_of_its_radius():
    image = render_scene('<geom type="sphere" size="0.2" rgba="1 0 0 1"/>')
    assert covered(image).sum() * PIXEL_AREA == pytest.approx(np.pi * 0.2**2, rel=0.02)


def test_box_rotated_about_the_view_axis_is_a_diamond_of_the_face_area():
    # A 0.3 m cube turned 45 degrees about x (the view axis): a square of side 0.3 standing on a corner.
    image = render_scene('<geom type="box" size="0.15 0.15 0.15" euler="45 0 0" rgba="0 1 0 1"/>')
    mask = covered(image)
    assert mask.sum() * PIXEL_AREA == pytest.approx(0.3**2, rel=0.03)
    rows, cols = np.nonzero(mask)
    diagonal_px = 0.3 * np.sqrt(2) / 0.01
    assert rows.max() - rows.min() + 1 == pytest.approx(diagonal_px, abs=2)
    assert cols.max() - cols.min() + 1 == pytest.approx(diagonal_px, abs=2)


def test_capsule_across_the_view_is_a_stadium():
    # Axis along y (across the image), radius 0.05, half-length 0.2: area 4 r h + pi r^2.
    image = render_scene('<geom type="capsule" fromto="0 -0.2 0 0 0.2 0" size="0.05" rgba="0 0 1 1"/>')
    assert covered(image).sum() * PIXEL_AREA == pytest.approx(4 * 0.05 * 0.2 + np.pi * 0.05**2, rel=0.03)


@pytest.mark.parametrize("sphere_x, visible", [(0.5, "sphere"), (-0.5, "box")])
def test_the_nearest_geom_wins(sphere_x, visible):
    # The eye is on +x: a sphere at x = +0.5 is in front of the box, at x = -0.5 behind it.
    image = render_scene(
        f'<geom type="box" size="0.1 0.3 0.3" rgba="0 1 0 1"/>'
        f'<geom type="sphere" size="0.1" pos="{sphere_x} 0 0" rgba="1 0 0 1"/>'
    )
    red, green = image[50, 50, 0], image[50, 50, 1]
    assert (red > green) if visible == "sphere" else (green > red)


def test_lift_scene_shows_the_cube_where_it_is():
    from envs.lift_mjx import task

    env = task.lift_env_for_rollout()
    state = jax.tree.map(lambda x: x[0], task.initial_states(100000, 1))
    image = np.asarray(dp_jax.sim_jit(env.render)(state))
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    cube = np.asarray(state.data.geom_xpos[-1])  # the cube is the last geom of the scene
    row, col = (round(v) for v in Camera().project(cube))
    r, g, b = image[row, col].astype(int)
    assert r > 2 * g and r > 2 * b, f"pixel at the projected cube centre is {image[row, col]}"
