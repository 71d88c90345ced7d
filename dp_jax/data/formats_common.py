"""What the dataset-format readers and writers share: key mappings and array checks."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from dp_jax.data.replay_buffer import DatasetError

ACTION_NAMES = ("action", "actions")
OBS_PREFIXES = ("observation.", "obs.")


def default_keys(feature_names: Iterable[str]) -> dict[str, str]:
    """Buffer key -> feature name for reading every given feature: ``observation.x`` / ``obs.x`` -> ``x``,
    ``action`` / ``actions`` -> ``action``, anything else under its own name."""
    keys = {}
    for name in feature_names:
        if name in ACTION_NAMES:
            key = "action"
        else:
            key = next((name[len(p) :] for p in OBS_PREFIXES if name.startswith(p)), name)
        if key in keys:
            raise DatasetError(f"features {keys[key]!r} and {name!r} both map to buffer key {key!r}; pass keys")
        keys[key] = name
    return keys


def default_feature_names(buffer_keys: Iterable[str]) -> dict[str, str]:
    """Buffer key -> feature name for writing (the inverse of default_keys): ``action`` stays, ``x`` ->
    ``observation.x``."""
    return {key: key if key == "action" else f"observation.{key}" for key in buffer_keys}


def parse_keys(text: str) -> dict[str, str] | None:
    """``"img=observation.image,action=action"`` -> {"img": "observation.image", "action": "action"}; "" -> None."""
    if not text:
        return None
    keys = {}
    for item in text.split(","):
        key, sep, name = item.partition("=")
        if not sep or not key or not name:
            raise ValueError(f"keys: expected comma-separated BUFFER_KEY=FEATURE pairs, got {item!r}")
        keys[key.strip()] = name.strip()
    return keys


def is_image(arr: np.ndarray) -> bool:
    """(N, H, W, C) uint8 with C in {1, 3}: stored as video frames."""
    return arr.ndim == 4 and arr.shape[-1] in (1, 3) and arr.dtype == np.uint8


def check_episode_rows(where: str, key: str, n_rows: int, length: int) -> None:
    """One-line DatasetError unless an episode's array ``key`` read from ``where`` has ``length`` rows."""
    if n_rows != length:
        raise DatasetError(f"{where}: {key} has {n_rows} rows but the episode has length {length}")


def missing_feature(where: str, name: str, available: Iterable[str]) -> DatasetError:
    return DatasetError(f"{where}: no feature {name!r} (has: {', '.join(sorted(available))})")


def select_keys(keys: Mapping[str, str] | None, available: Iterable[str], where: str) -> dict[str, str]:
    """The requested buffer key -> feature name mapping (default: every feature), checked against ``available``."""
    available = list(available)
    keys = default_keys(available) if keys is None else dict(keys)
    for name in keys.values():
        if name not in available:
            raise missing_feature(where, name, available)
    return keys
