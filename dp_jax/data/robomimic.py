"""robomimic hdf5 datasets as replay buffers (read with h5py).

Layout: ``data/demo_<N>/actions`` (T, action_dim), ``data/demo_<N>/obs/<key>`` (T, ...), optionally ``rewards``,
``dones``, ``states`` beside ``actions``. Demos are read in increasing N. Fields are named by their path inside a
demo with dots (``obs.agentview_image``, ``actions``), so ``formats_common.default_keys`` maps them to
``agentview_image`` and ``action``.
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


def _demo_fields(demo) -> list[str]:
    import h5py

    names = []
    demo.visit(lambda name: names.append(name) if isinstance(demo[name], h5py.Dataset) else None)
    return [n.replace("/", ".") for n in names]


def load_robomimic(
    path: str | os.PathLike, keys: Mapping[str, str] | None = None, progress: bool = False
) -> ReplayBuffer:
    """Load every ``data/demo_N`` of a robomimic hdf5 file as one episode.

    Args:
      keys: buffer key -> dotted field inside a demo, e.g. {"image": "obs.agentview_image", "action": "actions"}.
        Default: ``actions`` and every ``obs`` field of the first demo, named by ``default_keys``.

    Raises:
      DatasetError: the file is missing or not hdf5, has no demos, a demo lacks a field, or a field's row count
        differs from the demo's ``actions``.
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
        demos = sorted((n for n in f["data"] if re.fullmatch(r"demo_\d+", n)), key=lambda n: int(n[5:]))
        if not demos:
            raise DatasetError(f"{path}: no data/demo_N groups")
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
                arr = group[h5_name][()]
                length = len(arr) if length is None else length
                check_episode_rows(f"{path}:data/{demo}", h5_name, len(arr), length)
                parts[key].append(arr)
            lengths.append(length)
    data = {key: np.concatenate(chunks) for key, chunks in parts.items()}
    return ReplayBuffer(data=data, episode_ends=np.cumsum(lengths))
