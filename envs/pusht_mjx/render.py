"""Pure-JAX renderer of gym-pusht's Push-T observation image (the dataset's data/img), jit- and vmap-able.

gym-pusht 0.1.8 (``PushTEnv._draw`` / ``_get_img``) renders on a 512x512 pygame surface and resizes it with
``cv2.resize(img, (96, 96))``, i.e. ``INTER_LINEAR`` (cv2's default; no area averaging when shrinking: each output
pixel blends the 2x2 source pixels around ``(i + 0.5) * 512 / 96 - 0.5``). The 512 surface holds exactly seven
colours (no antialiasing), painted in this order:

1. background white (255, 255, 255);
2. the goal T, LightGreen (144, 238, 144): ``pygame.draw.polygon`` of each box at pose (256, 256, pi/4);
3. ``space.debug_draw`` with gym-pusht's ``DrawOptions`` (pymunk_override.py), which pymunk walks in this order
   (checked on pixels): the block's two boxes (bar, then stem), the agent, then the four walls on top:

   * each box: polygon filled with ``light_color(LightSlateGray)`` = round(1.2 * (119, 136, 153)) = (143, 163, 184),
     then each edge as a "fat segment" in LightSlateGray (119, 136, 153): ``pygame.draw.lines(width=4)``, a
     filled quad ``p1 -/+ o, p2 +/- o`` with ``o = round(2 * (|dy|, |dx|) / |d|)`` (not quite perpendicular for
     edges with dx * dy > 0, as in the source) and discs of radius 2 at both ends;
   * agent: disc r=15 RoyalBlue (65, 105, 225), then disc r=11 ``light_color`` (78, 126, 255);
   * walls (5,506)-(5,5), (5,5)-(506,5), (506,5)-(506,506), (5,506)-(506,506), radius 2: fat segments in
     LightGray (211, 211, 211).

All vertex and centre coordinates are rounded to integers first (``pymunk.pygame_util.to_pygame``: Python
``round``, i.e. half to even, like ``jnp.round``). This module reproduces pygame 2.6.1's integer rasterisation
rules (verified pixel for pixel against pygame in tests/test_pusht_mjx_render.py):

* filled polygon: scanlines y in [miny, maxy]; an edge (y1 < y2) is cut by scanline y if y1 <= y < y2, or if
  y == y2 == maxy; cut at ``x1 + floor((y - y1) * (x2 - x1) / (y2 - y1))``; the span between the cuts, inclusive;
* thick line (width 4): Bresenham from p1 to p2 (``err = dx/2`` or ``-dy/2``), a span [c - 1, c + 2] drawn at each
  step across the minor axis (x spans when |dx| <= |dy|); closed form: the minor coordinate at major step k is
  ``p1 + s * ceil((k * d_minor - floor(d_major / 2)) / d_major)``;
* filled disc of radius r centred on integer (cx, cy): rows cy - r .. cy + r - 1, row cy + j spans
  cx - w_r(j) .. cx + w_r(j) - 1 with pygame's midpoint widths (tables below);
* cv2 INTER_LINEAR on uint8 (its SIMD fixed-point path): weights ``a0 = round((1 - fx) * 2048)``, ``a1 = 2048 - a0``
  per axis; ``h = a0 * p0 + a1 * p1`` along x; ``out = ((b0 * (h0 >> 4)) >> 16) + ((b1 * (h1 >> 4)) >> 16) + 2 >> 2``.

Each output pixel reads only its 2x2 source pixels, so a render evaluates the scene at 4 points per output pixel.
The goal, background and walls are constant (precomputed); the block and the agent are evaluated only inside
fixed-size windows of output pixels around them (``windowed=True``, ~10x fewer points; identical output),
composited into the precomputed static image with ``dynamic_update_slice``.

Measured (2-core CPU, jit, batch 512, after compile): ~8.5k images/s; bit-exact (MAE 0) against gym-pusht's
96x96 observation on random in-bounds states; MAE ~0.08/255 against the dataset's data/img, the same as gym-pusht's
own render of data/state (the recorded images differ slightly from a re-render).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import dp_jax
from envs.pusht_mjx.coverage import GOAL_POSE, TEE_POLYGONS_LOCAL

__all__ = [
    "PALETTE",
    "SURFACE_SIZE",
    "render_labels_512",
    "render_pusht",
    "render_pusht_batch",
]

SURFACE_SIZE = 512

# Label -> RGB. 0 background, 1 goal, 2 block fill, 3 block outline, 4 agent rim, 5 agent centre, 6 walls.
PALETTE: np.ndarray = np.array(
    [
        [255, 255, 255],
        [144, 238, 144],
        [143, 163, 184],
        [119, 136, 153],
        [65, 105, 225],
        [78, 126, 255],
        [211, 211, 211],
    ],
    dtype=np.int32,
)
PALETTE.setflags(write=False)
BG, GOAL, FILL, EDGE, AGENT_RIM, AGENT_IN, WALL = range(7)

AGENT_RADIUS = 15
AGENT_INNER_RADIUS = 11  # round(15 - 4)
SEGMENT_RADIUS = 2  # gym-pusht's DrawOptions forces radius 2 on polygon outlines; the walls have radius 2

# pymunk's stored vertex order of the two boxes (chipmunk keeps them as a counter-clockwise hull): the outline
# edges are drawn from vertex i to vertex i+1 in this order (Bresenham's tie-breaking depends on direction).
_HULL_ORDER = (np.array([3, 2, 1, 0]), np.array([0, 3, 2, 1]))
TEE_HULL_LOCAL: np.ndarray = np.stack([TEE_POLYGONS_LOCAL[s][o] for s, o in enumerate(_HULL_ORDER)])
TEE_HULL_LOCAL.setflags(write=False)

WALLS = np.array(
    [[(5, 506), (5, 5)], [(5, 5), (506, 5)], [(506, 5), (506, 506)], [(5, 506), (506, 506)]], dtype=np.int32
)

# pygame 2.6.1 draw.circle(filled) half-widths w_r(j) for rows j = -r .. r-1 (symmetric: w(j) = w(-1-j)).
_CIRCLE_HALF = {
    2: [1, 2],
    11: [3, 5, 6, 8, 8, 9, 10, 10, 11, 11, 11],
    15: [3, 6, 8, 9, 10, 11, 12, 13, 13, 14, 14, 14, 15, 15, 15],
}
CIRCLE_WIDTHS = {r: np.array(h + h[::-1], dtype=np.int32) for r, h in _CIRCLE_HALF.items()}


# ----------------------------------------------------------------------------------------------------------------
# pygame rasterisation rules. Every primitive covers one interval of columns per row: each returns (lo, hi) int32
# arrays shaped like the row coordinates ``py`` (empty rows have lo > hi).
# ----------------------------------------------------------------------------------------------------------------
_BIG = 1 << 20
_EMPTY = (_BIG, -_BIG)


def _fill_convex(verts, py):
    """pygame.draw.polygon(width=0) of a convex polygon with integer vertices (n, 2)."""
    n = verts.shape[0]
    ys = verts[:, 1]
    miny, maxy = jnp.min(ys), jnp.max(ys)
    left = jnp.full(py.shape, _BIG, jnp.int32)
    right = -left
    for i in range(n):
        a, b = verts[i - 1], verts[i]
        swap = a[1] > b[1]
        x1 = jnp.where(swap, b[0], a[0])
        y1 = jnp.where(swap, b[1], a[1])
        x2 = jnp.where(swap, a[0], b[0])
        y2 = jnp.where(swap, a[1], b[1])
        nonflat = y1 != y2
        active = nonflat & (((py >= y1) & (py < y2)) | ((py == maxy) & (y2 == maxy)))
        den = jnp.where(nonflat, y2 - y1, 1)
        xi = x1 + jnp.floor_divide((py - y1) * (x2 - x1), den)
        left = jnp.where(active, jnp.minimum(left, xi), left)
        right = jnp.where(active, jnp.maximum(right, xi), right)
    rows = (py >= miny) & (py <= maxy)
    return jnp.where(rows, left, _BIG), jnp.where(rows, right, -_BIG)


def _ceil_div(a, b):
    return -jnp.floor_divide(-a, b)


def _thick_line4(p1, p2, py):
    """pygame.draw.lines(width=4) of one segment with integer end points."""
    x1, y1 = p1[0], p1[1]
    x2, y2 = p2[0], p2[1]
    dx, dy = jnp.abs(x2 - x1), jnp.abs(y2 - y1)
    sx = jnp.where(x2 > x1, 1, -1)
    sy = jnp.where(y2 > y1, 1, -1)
    # y-major (|dx| <= |dy|, thickness along x): row = y1 + sy k, centre x1 + sx ceil((k dx - floor(dy/2)) / dy).
    k = (py - y1) * sy
    xc = x1 + sx * _ceil_div(k * dx - dy // 2, jnp.maximum(dy, 1))
    ok = (k >= 0) & (k <= dy)
    lo_y, hi_y = jnp.where(ok, xc - 1, _BIG), jnp.where(ok, xc + 2, -_BIG)
    # x-major (thickness along y): column x1 + sx k has centre row y1 + sy m(k), m(k) = ceil((k dy - f) / dx),
    # f = floor(dx/2), nondecreasing; the row is covered where m(k) in [mlo, mlo + 3].
    f = dx // 2
    mlo = jnp.where(sy > 0, py - 2 - y1, y1 - py - 1)
    dyp = jnp.maximum(dy, 1)
    klo = jnp.where(dy > 0, jnp.floor_divide((mlo - 1) * dx + f, dyp) + 1, jnp.where(mlo <= 0, 0, _BIG))
    khi = jnp.where(dy > 0, jnp.floor_divide((mlo + 3) * dx + f, dyp), jnp.where(mlo + 3 >= 0, dx, -_BIG))
    klo, khi = jnp.maximum(klo, 0), jnp.minimum(khi, dx)
    nonempty = klo <= khi
    lo_x = jnp.where(nonempty, jnp.where(sx > 0, x1 + klo, x1 - khi), _BIG)
    hi_x = jnp.where(nonempty, jnp.where(sx > 0, x1 + khi, x1 - klo), -_BIG)
    ymajor = dx <= dy  # includes the single-point case, whose span is [x1 - 1, x1 + 2] on row y1
    return jnp.where(ymajor, lo_y, lo_x), jnp.where(ymajor, hi_y, hi_x)


def _disc(c, r: int, py):
    """pygame.draw.circle(width=0) of radius r (2, 11 or 15) centred on integer c."""
    j = py - c[1]
    w = jnp.asarray(CIRCLE_WIDTHS[r])[jnp.clip(j + r, 0, 2 * r - 1)]
    ok = (j >= -r) & (j < r)
    return jnp.where(ok, c[0] - w, _BIG), jnp.where(ok, c[0] + w - 1, -_BIG)


def _fat_segment(p1, p2, py, with_start_disc: bool = True):
    """gym-pusht DrawOptions.draw_fat_segment with radius 2 (integer end points, p1 != p2): list of intervals."""
    out = [_thick_line4(p1, p2, py)]
    d = (p2 - p1).astype(jnp.float32)
    o0, o1 = jnp.abs(d[1]), jnp.abs(d[0])
    scale = SEGMENT_RADIUS / jnp.sqrt(jnp.maximum(o0 * o0 + o1 * o1, 1.0))
    o = jnp.round(jnp.stack([o0, o1]) * scale).astype(jnp.int32)
    out.append(_fill_convex(jnp.stack([p1 - o, p1 + o, p2 + o, p2 - o]), py))
    if with_start_disc:
        out.append(_disc(p1, SEGMENT_RADIUS, py))
    out.append(_disc(p2, SEGMENT_RADIUS, py))
    return out


def _mask(intervals, px):
    """Union of per-row intervals [(lo, hi) each (..., H)] at columns px (W,): (..., H, W) bool."""
    m = None
    for lo, hi in intervals:
        mi = (px >= lo[..., None]) & (px <= hi[..., None])
        m = mi if m is None else m | mi
    return m


def _to_pygame(p):
    return jnp.round(p).astype(jnp.int32)


def _world_verts(local, pose):
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = c * local[..., 0] - s * local[..., 1] + pose[0]
    y = s * local[..., 0] + c * local[..., 1] + pose[1]
    return jnp.stack([x, y], -1)


def _paint_dynamic(labels, agent_pos, block_pose, px, py):
    """Paint the block and the agent over ``labels`` (H, W), the static scene at rows py (H,) x columns px (W,)."""
    verts = _to_pygame(_world_verts(jnp.asarray(TEE_HULL_LOCAL, jnp.float32), block_pose))  # (2, 4, 2)
    fill = _mask([jax.vmap(_fill_convex, (0, None))(verts, py)], px)  # (2, H, W)
    # Outline: the 4 fat segments of each box (each vertex disc is drawn twice, as the end of one edge and the
    # start of the next: once suffices), vectorised over (box, edge).
    seg = jax.vmap(jax.vmap(lambda a, b: _fat_segment(a, b, py, with_start_disc=False)))(
        verts, jnp.roll(verts, -1, axis=1)
    )  # 3 intervals, each (lo, hi) of shape (2, 4, H)
    edge = jnp.any(_mask(seg, px), axis=1)  # (2, H, W)
    for s in range(2):  # bar, then stem
        labels = jnp.where(fill[s], FILL, labels)
        labels = jnp.where(edge[s], EDGE, labels)
    c = _to_pygame(agent_pos)
    labels = jnp.where(_mask([_disc(c, AGENT_RADIUS, py)], px), AGENT_RIM, labels)
    labels = jnp.where(_mask([_disc(c, AGENT_INNER_RADIUS, py)], px), AGENT_IN, labels)
    return labels


# ----------------------------------------------------------------------------------------------------------------
# Static scene and resize tables (numpy, cached)
# ----------------------------------------------------------------------------------------------------------------
@dp_jax.sim_jit
def _static_512_jax():
    px = jnp.arange(SURFACE_SIZE, dtype=jnp.int32)
    py = px
    R = np.array([[np.cos(GOAL_POSE[2]), -np.sin(GOAL_POSE[2])], [np.sin(GOAL_POSE[2]), np.cos(GOAL_POSE[2])]])
    goal = np.round(np.einsum("ij,skj->ski", R, TEE_HULL_LOCAL) + GOAL_POSE[:2]).astype(np.int32)  # float64
    labels = jnp.zeros((SURFACE_SIZE, SURFACE_SIZE), jnp.int32)
    for s in range(2):
        labels = jnp.where(_mask([_fill_convex(jnp.asarray(goal[s]), py)], px), GOAL, labels)
    walls = []
    for a, b in WALLS:
        walls += _fat_segment(jnp.asarray(a), jnp.asarray(b), py)
    return labels, _mask(walls, px)


@functools.cache
def _static_512():
    """(512, 512) int32 labels of background + goal, and the (512, 512) bool wall mask (numpy)."""
    with jax.ensure_compile_time_eval():  # may be first called while tracing
        labels, wall = _static_512_jax()
    return np.asarray(labels), np.asarray(wall)


@functools.cache
def _resize_table(size: int):
    """cv2 INTER_LINEAR source indices (size, 2) and fixed-point weights (size, 2) for 512 -> size."""
    scale = SURFACE_SIZE / size
    f = ((np.arange(size) + 0.5) * scale - 0.5).astype(np.float32)
    i0 = np.floor(f).astype(np.int64)
    f = f - i0.astype(np.float32)
    low, high = i0 < 0, i0 >= SURFACE_SIZE - 1
    f = np.where(low | high, 0.0, f).astype(np.float32)
    i0 = np.clip(i0, 0, SURFACE_SIZE - 1)
    i1 = np.minimum(i0 + 1, SURFACE_SIZE - 1)
    w0 = np.round((np.float32(1.0) - f) * np.float32(2048.0)).astype(np.int32)
    idx = np.stack([i0, i1], -1).astype(np.int32)
    w = np.stack([w0, 2048 - w0], -1).astype(np.int32)
    return idx, w


def _resize_colors(labels, wy, wx):
    """labels (2h, 2w) at the 2x2 source pixels of h x w output pixels -> (h, w, 3) uint8 (cv2 INTER_LINEAR)."""
    col = jnp.asarray(PALETTE)[labels]  # (2h, 2w, 3) int32
    hh = col.shape[0] // 2
    ww = col.shape[1] // 2
    col = col.reshape(hh, 2, ww, 2, 3)
    h = wx[None, None, :, 0, None] * col[:, :, :, 0] + wx[None, None, :, 1, None] * col[:, :, :, 1]  # (h,2,w,3)
    h = h >> 4
    out = ((wy[:, 0, None, None] * h[:, 0]) >> 16) + ((wy[:, 1, None, None] * h[:, 1]) >> 16)
    return ((out + 2) >> 2).astype(jnp.uint8)


@functools.cache
def _static_samples(size: int):
    """The static scene at the 2x2 source pixels of every output pixel: labels (2 size, 2 size) int32 (walls
    included) and the wall mask (2 size, 2 size) bool, numpy."""
    labels, wall = _static_512()
    idx, _ = _resize_table(size)
    sel = np.ix_(idx.reshape(-1), idx.reshape(-1))
    return np.where(wall, WALL, labels)[sel].astype(np.int32), wall[sel]


@functools.cache
def _static_image(size: int):
    lab, _ = _static_samples(size)
    _, w = _resize_table(size)
    with jax.ensure_compile_time_eval():
        return np.asarray(_resize_colors(jnp.asarray(lab), jnp.asarray(w), jnp.asarray(w)))


def _window_sizes(size: int):
    scale = SURFACE_SIZE / size
    # Block pixels lie within [min vertex - 3, max vertex + 3] (outline widths) and the T's diameter is 141.5 px.
    block = min(size, int(np.ceil(152.0 / scale)) + 3)
    agent = min(size, int(np.ceil(34.0 / scale)) + 3)
    return block, agent


# ----------------------------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------------------------
def _render_region(agent_pos, block_pose, r0, c0, nh: int, nw: int, size: int):
    """Output pixels [r0, r0 + nh) x [c0, c0 + nw): (nh, nw, 3) uint8."""
    idx_np, w_np = _resize_table(size)
    idx, w = jnp.asarray(idx_np), jnp.asarray(w_np)
    lab_np, wall_np = _static_samples(size)
    ridx = jax.lax.dynamic_slice(idx, (r0, 0), (nh, 2)).reshape(-1)  # (2 nh,) source rows
    cidx = jax.lax.dynamic_slice(idx, (c0, 0), (nw, 2)).reshape(-1)
    labels = jax.lax.dynamic_slice(jnp.asarray(lab_np), (2 * r0, 2 * c0), (2 * nh, 2 * nw))
    wall = jax.lax.dynamic_slice(jnp.asarray(wall_np), (2 * r0, 2 * c0), (2 * nh, 2 * nw))
    labels = jnp.where(wall, WALL, _paint_dynamic(labels, agent_pos, block_pose, cidx, ridx))
    wy = jax.lax.dynamic_slice(w, (r0, 0), (nh, 2))
    wx = jax.lax.dynamic_slice(w, (c0, 0), (nw, 2))
    return _resize_colors(labels, wy, wx)


def _window_start(lo, idx, n: int, size: int):
    """First output index whose second source pixel reaches ``lo``, clipped so that the window fits."""
    start = jnp.sum((idx[:, 1] < lo).astype(jnp.int32))
    return jnp.clip(start, 0, size - n)


def render_pusht(agent_pos, block_pose, size: int = 96, windowed: bool = True) -> jax.Array:
    """gym-pusht's observation image of a Push-T state: (size, size, 3) uint8.

    agent_pos: (2,) agent (x, y) in pixels; block_pose: (3,) block (x, y, angle) (pymunk body position and angle,
    as in data/state[2:5]). ``size`` is static (96 for the dataset and gym-pusht's default observation). Pure JAX:
    wrap in jax.jit / jax.vmap (see :func:`render_pusht_batch`). ``windowed=False`` evaluates every output pixel
    (same result, ~3x slower).

    Bit-exact with gym-pusht's observation for states whose block vertices lie on the 512x512 surface (always the
    case in physics, the walls span 3..508); pygame clips lines that leave the surface before running Bresenham,
    which is not reproduced."""
    agent_pos = jnp.asarray(agent_pos, jnp.float32)
    block_pose = jnp.asarray(block_pose, jnp.float32)
    if not windowed:
        return _render_region(agent_pos, block_pose, 0, 0, size, size, size)
    idx = jnp.asarray(_resize_table(size)[0])
    img = jnp.asarray(_static_image(size))
    nb, na = _window_sizes(size)
    verts = _world_verts(jnp.asarray(TEE_HULL_LOCAL, jnp.float32), block_pose).reshape(-1, 2)
    lo = jnp.floor(jnp.min(verts, 0)).astype(jnp.int32) - 3
    br0 = _window_start(lo[1], idx, nb, size)
    bc0 = _window_start(lo[0], idx, nb, size)
    patch = _render_region(agent_pos, block_pose, br0, bc0, nb, nb, size)
    img = jax.lax.dynamic_update_slice(img, patch, (br0, bc0, 0))
    c = _to_pygame(agent_pos)
    ar0 = _window_start(c[1] - AGENT_RADIUS - 1, idx, na, size)
    ac0 = _window_start(c[0] - AGENT_RADIUS - 1, idx, na, size)
    patch = _render_region(agent_pos, block_pose, ar0, ac0, na, na, size)
    return jax.lax.dynamic_update_slice(img, patch, (ar0, ac0, 0))


@dp_jax.sim_jit(static_argnames=("size", "windowed"))
def render_pusht_batch(agent_pos, block_pose, size: int = 96, windowed: bool = True) -> jax.Array:
    """Jitted vmap of :func:`render_pusht`: (B, 2), (B, 3) -> (B, size, size, 3) uint8."""
    return jax.vmap(lambda a, b: render_pusht(a, b, size=size, windowed=windowed))(agent_pos, block_pose)


def render_labels_512(agent_pos, block_pose) -> jax.Array:
    """The full 512x512 label map (indices into :data:`PALETTE`) of gym-pusht's pygame surface, for testing."""
    static_lab_np, wall_np = _static_512()
    px = jnp.arange(SURFACE_SIZE, dtype=jnp.int32)
    py = px
    labels = _paint_dynamic(
        jnp.asarray(static_lab_np),
        jnp.asarray(agent_pos, jnp.float32),
        jnp.asarray(block_pose, jnp.float32),
        px,
        py,
    )
    return jnp.where(jnp.asarray(wall_np), WALL, labels)
