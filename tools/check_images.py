r"""Finds corrupted camera frames in a robomimic-layout hdf5 dataset.

  python tools/check_images.py DATASET.hdf5 [--threshold=30] [--out=report.json]

A rendered scene is smooth: horizontally adjacent pixels differ by ~4 levels on average (0-255 scale; robosuite's
84x84 Square cameras). A frame read back from an offscreen buffer that was not drawn (seen on the GPU machine's
NVIDIA EGL when 16 processes made their envs at the same instant: benchmarks/GPU.md, session 28) is noise, ~75
levels. Each frame whose mean adjacent-pixel difference exceeds ``--threshold`` is flagged.
Prints one line per camera (frames, flagged, demos with a flagged frame) and the first flagged (demo, step) pairs;
writes them as JSON with ``--out``; exits 1 if any frame is flagged. Needs numpy and h5py only (envs.robosuite_expert.noise_frames).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.robosuite_expert import noise_frames
from envs.robosuite_worker import NOISE_LEVELS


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
        report = noise_frames(args.dataset, args.threshold)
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
