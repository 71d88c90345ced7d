r"""Host time of one jitted call as a function of its argument count (the dispatch overhead per argument).

  python benchmarks/dispatch_overhead.py [--counts=1,50,100,200,400] [--calls=500] [--out=dispatch.json]

Why: the exported two-view policy takes ~400 weight arrays, and on an H200 its one-step (DDIM 1) call took 3.5 ms
of wall time for 0.93 ms of GPU work (benchmarks/NOTES.md, session 39). If that ~2.5 ms grows with the arguments,
fewer, larger weight buffers are the fix. Each row jits a function that reads one element of every one of N
device-resident (256,) bfloat16 arrays and adds them (so none is pruned; one small kernel), and times calls
host to host (call + block_until_ready) after 20 warm-up calls. The JSON has p50/p99 us per row and the
least-squares slope in us per argument.
"""

from __future__ import annotations

import datetime
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from dp_jax import cli, train

_COUNTS = flags.DEFINE_list("counts", ["1", "50", "100", "200", "400"], "Argument counts to time.")
_CALLS = flags.DEFINE_integer("calls", 500, "Timed calls per count.")
_OUT = flags.DEFINE_string("out", None, "JSON output path.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")


def sum_of_firsts(*arrays: jax.Array) -> jax.Array:
    """(1,) float32: the sum of every array's first element."""
    return sum(a[:1].astype(jnp.float32) for a in arrays)


def time_call(n: int, calls: int) -> np.ndarray:
    """Host-to-host us of each of `calls` calls of the jitted sum_of_firsts on n device arrays."""
    arrays = [jax.device_put(jnp.full((256,), i, jnp.bfloat16)) for i in range(n)]
    fn = jax.jit(sum_of_firsts)
    for _ in range(20):
        fn(*arrays).block_until_ready()
    us = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(*arrays).block_until_ready()
        us[i] = (time.perf_counter() - t0) * 1e6
    return us


def main(argv):
    del argv
    counts = [int(c) for c in _COUNTS.value]
    if min(counts) < 1 or _CALLS.value < 1:
        raise ValueError(f"--counts={_COUNTS.value} and --calls={_CALLS.value} must be positive")
    rows = []
    for n in counts:
        us = time_call(n, _CALLS.value)
        rows.append({"args": n, "p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))})
        print(f"{n:5d} arguments: p50 {rows[-1]['p50_us']:8.1f} us, p99 {rows[-1]['p99_us']:8.1f} us", flush=True)
    slope = float(np.polyfit(counts, [r["p50_us"] for r in rows], 1)[0]) if len(counts) > 1 else None
    if slope is not None:
        print(f"{slope:.2f} us per argument (least squares over the p50s)")
    result = {
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "commit": _COMMIT.value,
        "date": datetime.date.today().isoformat(),
        "rows": rows,
        "us_per_argument": slope,
    }
    if _OUT.value:
        train.write_json_atomic(Path(_OUT.value), result)


if __name__ == "__main__":
    cli.run(main)
