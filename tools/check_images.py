r"""Finds corrupted camera frames in a robomimic-layout hdf5 dataset.

  python tools/check_images.py DATASET.hdf5 [--threshold=30] [--out=report.json]

A rendered scene is smooth: horizontally adjacent pixels differ by ~4 levels on average (0-255 scale; robosuite's
84x84 Square cameras). A frame read back from an offscreen buffer that was not drawn (seen on the GPU machine's
NVIDIA EGL when 16 processes made their envs at the same instant: benchmarks/GPU.md, session 28) is noise, ~75
levels. Each frame whose mean adjacent-pixel difference exceeds ``--threshold`` is flagged.
Prints one line per camera (frames, flagged, demos with a flagged frame) and the first flagged (demo, step) pairs;
writes them as JSON with ``--out``; exits 1 if any frame is flagged. Needs numpy and h5py only.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.robosuite_worker import NOISE_LEVELS, roughness


def _demo_order(name: str) -> tuple[int, str]:
    """demo_2 before demo_10: the trailing number, then the name (names without one first)."""
    digits = re.search(r"\d+$", name)
    return (int(digits.group()) if digits else -1, name)


def check(path: Path, threshold: float) -> dict:
    """{camera key: {"frames", "flagged", "demos_flagged", "first": [[demo, step, roughness], ...] (<= 10)}}."""
    import h5py

    report: dict = {}
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: no 'data' group (not a robomimic-layout dataset)")
        for demo in sorted(f["data"], key=_demo_order):
            obs = f["data"][demo].get("obs", {})
            for key in obs:
                if obs[key].ndim != 4 or obs[key].dtype != np.uint8:
                    continue  # not a camera
                r = roughness(obs[key][()])
                entry = report.setdefault(key, {"frames": 0, "flagged": 0, "demos_flagged": 0, "first": []})
                bad = np.flatnonzero(r > threshold)
                entry["frames"] += len(r)
                entry["flagged"] += len(bad)
                entry["demos_flagged"] += int(len(bad) > 0)
                for t in bad[: 10 - len(entry["first"])]:
                    entry["first"].append([demo, int(t), round(float(r[t]), 1)])
    if not report:
        raise ValueError(f"{path}: no camera observations (uint8 (T, H, W, C) arrays under data/<demo>/obs)")
    return report


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="robomimic-layout hdf5 file")
    p.add_argument(
        "--threshold",
        type=float,
        default=NOISE_LEVELS,
        help=f"flag above this many levels (default {NOISE_LEVELS:g})",
    )
    p.add_argument("--out", type=Path, default=None, help="JSON report")
    args = p.parse_args(argv)
    if not args.dataset.is_file():
        p.error(f"dataset {args.dataset} does not exist")
    try:
        report = check(args.dataset, args.threshold)
    except (ValueError, OSError) as e:
        sys.exit(f"check_images: {e}")
    for key, e in report.items():
        print(
            f"{key}: {e['flagged']} of {e['frames']} frames flagged, in {e['demos_flagged']} demos; first: {e['first']}"
        )
    if args.out:
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(
            json.dumps({"dataset": str(args.dataset), "threshold": args.threshold, "cameras": report}, indent=1)
        )
        tmp.replace(args.out)
    sys.exit(1 if any(e["flagged"] for e in report.values()) else 0)


if __name__ == "__main__":
    main()
