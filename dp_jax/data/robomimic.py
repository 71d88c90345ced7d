"""robomimic hdf5 datasets as replay buffers (read with h5py).

Layout: ``data/demo_<N>/actions`` (T, action_dim), ``data/demo_<N>/obs/<key>`` (T, ...), optionally ``rewards``,
``dones``, ``states`` beside ``actions``; optionally ``mask/<filter_key>`` (e.g. ``train``, ``valid``, ``20_percent``):
a 1-D array of demo names (bytes). Demos are read in increasing N, one at a time. Fields are named by their path
inside a demo with dots (``obs.agentview_image``, ``actions``), so ``formats_common.default_keys`` maps them to
``agentview_image`` and ``action``. Image observations (N, H, W, 3) come back uint8, low-dim ones as stored.

Absolute actions (robomimic's ``OSC_POSE`` with ``control_delta=False``) are per arm position 3 (m, world) +
axis-angle 3 (rad) + gripper 1. Diffusion Policy trains on position + 6D rotation + gripper (10 per arm):
:func:`abs_actions_to_rot6d` converts, :func:`rot6d_to_abs_actions` converts back, and
:func:`abs_action_identity_dims` lists the dims its normalizer leaves as they are (rotation and gripper).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dp_jax.data.formats_common import check_episode_rows, select_keys
from dp_jax.data.replay_buffer import DatasetError, ReplayBuffer

# Per-demo arrays that are not observations or actions; not read unless asked for.
BOOKKEEPING = ("rewards", "dones", "states")
ABS_DIM, ROT6D_DIM = 7, 10  # per arm: pos 3 + axis-angle 3 + gripper 1; pos 3 + rot6d 6 + gripper 1


def abs_actions_to_rot6d(actions: np.ndarray) -> np.ndarray:
    """(..., 7 * n_arms) absolute pos + axis-angle + gripper -> (..., 10 * n_arms) pos + rot6d + gripper, float32.

    rot6d is the first two rows of the rotation matrix (``dp_jax.rotation`` conventions).
    """
    from dp_jax import rotation

    actions = np.asarray(actions, np.float32)
    if actions.shape[-1] % ABS_DIM:
        raise ValueError(f"absolute actions: last dim {actions.shape[-1]} is not a multiple of {ABS_DIM}")
    arms = actions.reshape(*actions.shape[:-1], -1, ABS_DIM)
    rot6d = np.asarray(rotation.matrix_to_rot6d(rotation.axis_angle_to_matrix(arms[..., 3:6])))
    out = np.concatenate([arms[..., :3], rot6d, arms[..., 6:]], axis=-1)
    return out.reshape(*actions.shape[:-1], -1)


def rot6d_to_abs_actions(actions: np.ndarray) -> np.ndarray:
    """Inverse of :func:`abs_actions_to_rot6d`: (..., 10 * n_arms) -> (..., 7 * n_arms) float32, axis-angle with
    angle in [0, pi]; a 6D part that is not orthonormal (a policy's output) is projected by Gram-Schmidt."""
    from dp_jax import rotation

    actions = np.asarray(actions, np.float32)
    if actions.shape[-1] % ROT6D_DIM:
        raise ValueError(f"rot6d actions: last dim {actions.shape[-1]} is not a multiple of {ROT6D_DIM}")
    arms = actions.reshape(*actions.shape[:-1], -1, ROT6D_DIM)
    axis_angle = np.asarray(rotation.matrix_to_axis_angle(rotation.rot6d_to_matrix(arms[..., 3:9])))
    out = np.concatenate([arms[..., :3], axis_angle, arms[..., 9:]], axis=-1)
    return out.reshape(*actions.shape[:-1], -1)


def abs_action_identity_dims(n_arms: int) -> tuple[int, ...]:
    """Dims of a (10 * n_arms) rot6d action the normalizer leaves as is: every arm's rot6d (6) and gripper (1);
    only positions are min-max normalized, as the reference's abs-action normalizer does."""
    return tuple(a * ROT6D_DIM + i for a in range(n_arms) for i in range(3, ROT6D_DIM))


def demo_names(f, path: Path, filter_key: str | None = None) -> list[str]:
    """Demo group names in increasing N, restricted to ``mask/<filter_key>`` when given."""
    demos = sorted((n for n in f["data"] if re.fullmatch(r"demo_\d+", n)), key=lambda n: int(n[5:]))
    if not demos:
        raise DatasetError(f"{path}: no data/demo_N groups")
    if not filter_key:
        return demos
    masks = f.get("mask")
    if masks is None or filter_key not in masks:
        have = ", ".join(sorted(masks)) if masks is not None else "no mask group"
        raise DatasetError(f"{path}: no filter key mask/{filter_key} (has: {have})")
    chosen = [n.decode() if isinstance(n, bytes) else str(n) for n in masks[filter_key][()]]
    unknown = sorted(set(chosen) - set(demos))
    if unknown:
        raise DatasetError(f"{path}: mask/{filter_key} names demos that do not exist: {', '.join(unknown[:3])}")
    return sorted(chosen, key=lambda n: int(n[5:]))


def _as_stored(arr: np.ndarray) -> np.ndarray:
    """Images (N, H, W, 1|3) stored as float -> uint8 (rounded, clipped); anything else unchanged."""
    if arr.ndim == 4 and arr.shape[-1] in (1, 3) and arr.dtype != np.uint8:
        return np.clip(np.rint(arr), 0, 255).astype(np.uint8)
    return arr


def _demo_fields(demo) -> list[str]:
    import h5py

    names = []
    demo.visit(lambda name: names.append(name) if isinstance(demo[name], h5py.Dataset) else None)
    return [n.replace("/", ".") for n in names]


def load_robomimic(
    path: str | os.PathLike,
    keys: Mapping[str, str] | None = None,
    progress: bool = False,
    filter_key: str | None = None,
) -> ReplayBuffer:
    """Load every ``data/demo_N`` of a robomimic hdf5 file (or those of ``mask/<filter_key>``) as one episode.

    Args:
      keys: buffer key -> dotted field inside a demo, e.g. {"image": "obs.agentview_image", "action": "actions"}.
        Default: ``actions`` and every ``obs`` field of the first demo, named by ``default_keys``.
      filter_key: read only the demos listed in ``mask/<filter_key>`` (robomimic's ``train`` / ``valid``).

    Raises:
      DatasetError: the file is missing or not hdf5, has no demos or no such filter key, a demo lacks a field, or
        a field's row count differs from the demo's first field.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path}: not an hdf5 file ({err})") from None
    with f:
        if "data" not in f:
            raise DatasetError(f"{path}: no group 'data'; not a robomimic file")
        demos = demo_names(f, path, filter_key)
        fields = _demo_fields(f["data"][demos[0]])
        keys = select_keys(
            keys,
            [n for n in fields if n not in BOOKKEEPING] if keys is None else fields,
            f"{path}:data/{demos[0]}",
        )
        if progress:
            from tqdm import tqdm

            demos = tqdm(demos, desc=f"reading {path.name}", unit="demo")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        lengths = []
        for demo in demos:
            group = f["data"][demo]
            length = None
            for key, name in keys.items():
                h5_name = name.replace(".", "/")
                if h5_name not in group:
                    raise DatasetError(f"{path}:data/{demo}: no dataset {h5_name!r}")
                arr = _as_stored(group[h5_name][()])
                length = len(arr) if length is None else length
                check_episode_rows(f"{path}:data/{demo}", h5_name, len(arr), length)
                parts[key].append(arr)
            lengths.append(length)
    data = {key: np.concatenate(chunks) for key, chunks in parts.items()}
    return ReplayBuffer(data=data, episode_ends=np.cumsum(lengths))
