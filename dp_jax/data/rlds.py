"""RLDS datasets (episodes of ``steps`` in a TFDS dataset) as replay buffers, through tensorflow-datasets.

TensorFlow is optional (the ``rlds`` extra); it is imported only when an RLDS dataset is read.

An RLDS episode is a dict with a ``steps`` sub-dataset; each step holds ``observation`` (a dict), ``action``,
``reward``, ``discount``, ``is_first``, ``is_last``, ``is_terminal`` and possibly more. Nested step fields are
named by joining their path with dots (``observation.image``), so the same key mappings work as for LeRobot.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dp_jax.data.formats_common import check_episode_rows, select_keys
from dp_jax.data.replay_buffer import DatasetError, ReplayBuffer

# Step fields that describe the episode's structure, not the robot; not read unless asked for.
BOOKKEEPING = ("is_first", "is_last", "is_terminal", "reward", "discount")


def _flatten(tree, prefix: str = "") -> dict:
    """Nested dicts (or tfds FeaturesDicts) -> {"a.b": leaf}."""
    out = {}
    for name, value in tree.items():
        if hasattr(value, "items"):
            out |= _flatten(value, f"{prefix}{name}.")
        else:
            out[f"{prefix}{name}"] = value
    return out


def load_rlds(
    path: str | os.PathLike, keys: Mapping[str, str] | None = None, split: str = "train", progress: bool = False
) -> ReplayBuffer:
    """Load the episodes of a locally prepared TFDS/RLDS dataset as a ReplayBuffer.

    Args:
      path: a TFDS dataset directory (the one holding dataset_info.json and features.json, i.e.
        ``<data_dir>/<name>/<version>``), opened with ``tfds.builder_from_directory``.
      keys: buffer key -> dotted step field, e.g. {"image": "observation.image", "action": "action"}. Default:
        every numeric step field but the RLDS bookkeeping ones, named by ``formats_common.default_keys``.
      split: the TFDS split.
      progress: show a tqdm bar over episodes.

    Returns:
      Episodes in the split's order, one row per step; arrays keep the TFDS feature dtypes (images uint8).

    Raises:
      DatasetError: not a TFDS directory, no ``steps`` feature, a missing step field, or an empty episode.
      ImportError: tensorflow-datasets is not installed (``pip install dp-jax[rlds]``).
    """
    try:
        import tensorflow_datasets as tfds
    except ImportError as err:
        raise ImportError(f"reading RLDS needs tensorflow-datasets: pip install 'dp-jax[rlds]' ({err})") from None

    root = Path(path)
    if not (root / "dataset_info.json").is_file():
        raise DatasetError(f"{root / 'dataset_info.json'}: not found; {root} is not a TFDS dataset directory")
    builder = tfds.builder_from_directory(str(root))
    features = builder.info.features
    if "steps" not in features:
        raise DatasetError(f"{root / 'features.json'}: no 'steps' feature; not an RLDS dataset")
    step_spec = _flatten(features["steps"].feature if hasattr(features["steps"], "feature") else {})
    numeric = [n for n, f in step_spec.items() if n not in BOOKKEEPING and np.dtype(f.np_dtype).kind in "biuf"]
    keys = select_keys(keys, numeric if keys is None else step_spec, root / "features.json")
    if split not in builder.info.splits:
        raise DatasetError(f"{root}: no split {split!r} (has: {', '.join(builder.info.splits)})")

    ds = builder.as_dataset(split=split, shuffle_files=False)
    n_episodes = builder.info.splits[split].num_examples
    if progress:
        from tqdm import tqdm

        episodes = tqdm(ds, total=n_episodes, desc=f"reading {root.name}", unit="episode")
    else:
        episodes = ds
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    lengths = []
    for i, episode in enumerate(episodes):
        steps = [_flatten(step) for step in tfds.as_numpy(episode["steps"])]
        if not steps:
            raise DatasetError(f"{root}: episode {i} of split {split!r} has no steps")
        length = len(steps)
        for key, name in keys.items():
            arr = np.stack([step[name] for step in steps])
            check_episode_rows(f"{root} episode {i}", name, len(arr), length)
            parts[key].append(arr)
        lengths.append(length)
    if not lengths:
        raise DatasetError(f"{root}: split {split!r} has no episodes")
    data = {key: np.concatenate(chunks) for key, chunks in parts.items()}
    return ReplayBuffer(data=data, episode_ends=np.cumsum(lengths))
