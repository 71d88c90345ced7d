"""Per-dimension affine normalizer (Diffusion Policy's "limits" mode).

Stats are plain dicts of arrays, ``{"scale": (D,), "offset": (D,), "input_min": (D,), "input_max": (D,)}``, so
they are a pytree (pass them through ``jax.jit`` as an argument) and serialise to JSON. ``normalize`` computes
``x * scale + offset`` along the last axis of ``x``; it never branches on values, so it traces under jit and
works on numpy and jax arrays alike.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

Stats = dict  # {"scale", "offset", "input_min", "input_max"} -> (D,) float32 arrays


def fit_limits(
    x: np.ndarray,
    output_min: float = -1.0,
    output_max: float = 1.0,
    range_eps: float = 1e-4,
    identity_dims: Sequence[int] | None = None,
) -> Stats:
    """Fit stats mapping each dimension's [min, max] over ``x`` onto [output_min, output_max].

    Args:
      x: (N, D) samples (the caller flattens time/batch axes into N).
      output_min, output_max: target range of normalized values.
      range_eps: a dimension whose input range (max - min) is below this is only shifted (scale 1), so a constant
        dimension lands at the middle of the output range instead of being blown up by 1/range.
      identity_dims: dimension indices left untouched (scale 1, offset 0), e.g. rotation or gripper dims.

    Returns:
      Stats dict of (D,) float32 arrays: scale, offset, input_min, input_max.
    """
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"normalizer.fit_limits: expected a non-empty (N, D) array, got shape {x.shape}")
    # Fit in float64 so the stats are as exact as float32 can hold.
    input_min = x.min(axis=0).astype(np.float64)
    input_max = x.max(axis=0).astype(np.float64)
    out_range = output_max - output_min

    input_range = input_max - input_min
    ignore = input_range < range_eps
    input_range[ignore] = out_range
    scale = out_range / input_range
    offset = output_min - scale * input_min
    offset[ignore] = (output_max + output_min) / 2 - input_min[ignore]

    if identity_dims is not None:
        dims = np.asarray(identity_dims, dtype=np.int64)
        scale[dims] = 1.0
        offset[dims] = 0.0

    return {
        "scale": scale.astype(np.float32),
        "offset": offset.astype(np.float32),
        "input_min": input_min.astype(np.float32),
        "input_max": input_max.astype(np.float32),
    }


def image_stats(channels: int = 3) -> Stats:
    """Stats mapping images in [0, 1] (per channel, last axis) onto [-1, 1]: scale 2, offset -1."""
    return {
        "scale": np.full((channels,), 2.0, np.float32),
        "offset": np.full((channels,), -1.0, np.float32),
        "input_min": np.zeros((channels,), np.float32),
        "input_max": np.ones((channels,), np.float32),
    }


def normalize(x, stats: Mapping):
    """``x * scale + offset``; x is (..., D), numpy or jax; returns the same shape."""
    return x * stats["scale"] + stats["offset"]


def unnormalize(y, stats: Mapping):
    """Inverse of ``normalize``: ``(y - offset) / scale``; y is (..., D)."""
    return (y - stats["offset"]) / stats["scale"]


def stats_to_json(stats_by_key: Mapping[str, Mapping]) -> dict:
    """``{key: {name: (D,) array}}`` -> the same nesting with lists of floats (json.dump-able)."""
    return {
        key: {name: np.asarray(value, dtype=np.float32).tolist() for name, value in stats.items()}
        for key, stats in stats_by_key.items()
    }


def stats_from_json(d: Mapping[str, Mapping]) -> dict[str, dict[str, np.ndarray]]:
    """Inverse of ``stats_to_json``: lists back to float32 numpy arrays."""
    return {
        key: {name: np.asarray(value, dtype=np.float32) for name, value in stats.items()}
        for key, stats in d.items()
    }
