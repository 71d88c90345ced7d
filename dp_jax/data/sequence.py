"""Train/val episode split and fixed-horizon window indexing (the reference SequenceSampler, precomputed).

Instead of slicing and padding each sample, every window is a row of buffer indices; padding repeats an
episode's first/last frame by clipping the indices. A batch of windows is then one gather,
``array[table[rows]]`` -> (B, horizon, ...), which is the same operation in numpy and in jax.
"""

from __future__ import annotations

import numpy as np


def episode_split(
    n_episodes: int, val_ratio: float, max_train_episodes: int | None = None, seed: int = 42
) -> tuple[np.ndarray, np.ndarray]:
    """Split episodes into train and val exactly as the reference (get_val_mask + downsample_mask).

    Args:
      n_episodes: episodes in the buffer.
      val_ratio: fraction of episodes held out; at least 1 and at most n_episodes - 1 when > 0.
      max_train_episodes: if set, the train set is subsampled (same seed) down to this many episodes.
      seed: numpy default_rng seed, used for both draws.

    Returns:
      (train_mask, val_mask): (n_episodes,) bool, disjoint.
    """
    val_mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio > 0:
        n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
        rng = np.random.default_rng(seed)
        val_mask[rng.choice(n_episodes, size=n_val, replace=False)] = True

    train_mask = ~val_mask
    if max_train_episodes is not None and train_mask.sum() > max_train_episodes:
        idxs = np.nonzero(train_mask)[0]
        # A fresh generator with the same seed, as the reference does.
        rng = np.random.default_rng(seed)
        keep = idxs[rng.choice(len(idxs), size=int(max_train_episodes), replace=False)]
        train_mask = np.zeros(n_episodes, dtype=bool)
        train_mask[keep] = True
    return train_mask, val_mask


def window_index_table(
    episode_ends: np.ndarray,
    horizon: int,
    pad_before: int = 0,
    pad_after: int = 0,
    episode_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Buffer indices of every fixed-length window, padded by repeating episode edge frames.

    For each selected episode [start, end) of length L, window starts s run over -pad_before .. L - horizon +
    pad_after (L - horizon + pad_before + pad_after + 1 windows, none if that is <= 0), in episode order, and the
    window's row is clip(start + s + arange(horizon), start, end - 1).

    Args:
      episode_ends: (n_episodes,) cumulative episode ends.
      horizon: steps per window.
      pad_before, pad_after: how far windows may hang over the episode's start/end (the overhang repeats the
        first/last frame).
      episode_mask: (n_episodes,) bool, episodes to draw windows from (default: all).

    Returns:
      (n_windows, horizon) int32 buffer indices.
    """
    episode_ends = np.asarray(episode_ends, dtype=np.int64)
    if episode_mask is None:
        episode_mask = np.ones(len(episode_ends), dtype=bool)
    episode_mask = np.asarray(episode_mask, dtype=bool)
    if episode_mask.shape != episode_ends.shape:
        raise ValueError(f"episode_mask shape {episode_mask.shape} != episode_ends shape {episode_ends.shape}")
    starts = np.concatenate([[0], episode_ends[:-1]])
    offsets = np.arange(horizon, dtype=np.int64)

    tables = [np.zeros((0, horizon), dtype=np.int32)]
    for start, end in zip(starts[episode_mask], episode_ends[episode_mask]):
        window_starts = np.arange(-pad_before, end - start - horizon + pad_after + 1, dtype=np.int64)
        rows = start + window_starts[:, None] + offsets[None, :]
        tables.append(np.clip(rows, start, end - 1).astype(np.int32))
    return np.concatenate(tables, axis=0)
