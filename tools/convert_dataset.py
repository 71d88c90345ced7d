"""Convert a demonstration dataset between formats, then re-read the output and check it equals the input.

    python tools/convert_dataset.py --from=zarr --to=lerobot --in=pusht_cchi_v7_replay.zarr --out=pusht_lerobot
    python tools/convert_dataset.py --from=lerobot --to=zarr --in=pusht_lerobot --out=pusht_copy.zarr

Inputs: zarr (Diffusion Policy replay buffer), lerobot (v2.0/v2.1/v3.0), rlds (a TFDS directory; needs the
``rlds`` extra), robomimic (hdf5). Outputs: zarr, lerobot (v2.1 or v3.0, lossless video). Buffer keys come from
the input's names (``observation.x`` -> ``x``, ``actions`` -> ``action``) unless --keys says otherwise; LeRobot
output names them back (``x`` -> ``observation.x``).
"""

import sys
import time
from pathlib import Path

import numpy as np
from absl import flags

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dp_jax import cli
from dp_jax.data import formats
from dp_jax.data.formats_common import parse_keys
from dp_jax.data.replay_buffer import DatasetError

flags.DEFINE_enum("from", None, formats.READ_FORMATS, "Input format.", required=True)
flags.DEFINE_enum("to", None, formats.WRITE_FORMATS, "Output format.", required=True)
flags.DEFINE_string("in", None, "Input dataset path.", required=True)
flags.DEFINE_string("out", None, "Output dataset path (written to a temporary path, then renamed).", required=True)
flags.DEFINE_string(
    "keys", "", "Input arrays to read as BUFFER_KEY=INPUT_NAME pairs, comma-separated (default: all)."
)
flags.DEFINE_string("lerobot_version", "v3.0", "LeRobot codebase version to write: v2.1 or v3.0.")
flags.DEFINE_float("fps", 10.0, "Frames per second recorded in a LeRobot output (Push-T: 10).")
flags.DEFINE_string("task", "", "Task description for a LeRobot output.")
flags.DEFINE_bool("overwrite", False, "Replace an existing output.")
FLAGS = flags.FLAGS


def check_round_trip(expected, actual, where: str) -> None:
    """Raise DatasetError unless both buffers have the same episodes and identical arrays (dtype, shape, values)."""
    if not np.array_equal(expected.episode_ends, actual.episode_ends):
        raise DatasetError(f"{where}: round trip changed episode_ends")
    if sorted(expected.data) != sorted(actual.data):
        raise DatasetError(
            f"{where}: round trip changed the keys: {sorted(expected.data)} -> {sorted(actual.data)}"
        )
    for key, value in expected.data.items():
        got = actual.data[key]
        if got.dtype != value.dtype or got.shape != value.shape or not np.array_equal(got, value):
            raise DatasetError(
                f"{where}: round trip changed {key} ({value.dtype} {value.shape} -> {got.dtype} {got.shape})"
            )


def main(argv):
    if len(argv) > 1:
        raise ValueError(f"unexpected arguments: {' '.join(argv[1:])}")
    src, dst = getattr(FLAGS, "from"), FLAGS.to
    start = time.time()
    buffer = formats.load_dataset(src, getattr(FLAGS, "in"), parse_keys(FLAGS.keys), progress=True)
    print(
        f"read {buffer.n_episodes} episodes, {buffer.n_steps} steps: "
        + ", ".join(f"{k} {v.dtype} {list(v.shape[1:])}" for k, v in buffer.data.items())
    )
    options = {"fps": FLAGS.fps, "version": FLAGS.lerobot_version, "task": FLAGS.task} if dst == "lerobot" else {}
    formats.save_dataset(dst, FLAGS.out, buffer, overwrite=FLAGS.overwrite, progress=True, **options)
    if dst == "lerobot":
        from dp_jax.data.lerobot import load_lerobot

        again = load_lerobot(FLAGS.out, use_cache=False, progress=True)
    else:
        again = formats.load_dataset(dst, FLAGS.out)
    check_round_trip(buffer, again, FLAGS.out)
    print(f"wrote {FLAGS.out} ({dst}); re-read it: identical to the input ({time.time() - start:.1f} s)")


if __name__ == "__main__":
    cli.run(main)
