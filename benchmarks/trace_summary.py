"""Device time per kernel from a jax.profiler trace (used by step_profile.py and infer_latency.py)."""

from __future__ import annotations

import collections
import tempfile
from pathlib import Path

import jax


def trace_summary(run, calls: int = 2, top: int = 25) -> dict:
    """Runs run() `calls` times under jax.profiler and sums device-event time per line and per kernel name.

    Returns {"lines": {line: ms}, "events": {line: kernels}, "top": [{"line", "name", "ms", "count"}]}, all per call
    (divided by calls); busy ms well under the call's wall-clock time means the device waits on launches.
    """
    with tempfile.TemporaryDirectory(prefix="dp_jax_trace_") as trace_dir:
        with jax.profiler.trace(trace_dir):
            for _ in range(calls):
                jax.block_until_ready(run())
        (path,) = Path(trace_dir).rglob("*.xplane.pb")
        profile = jax.profiler.ProfileData.from_file(str(path))  # read into memory
    lines, events, kernels, counts = (collections.Counter() for _ in range(4))
    for plane in profile.planes:
        if not plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            for event in line.events:
                ms = event.duration_ns / 1e6 / calls
                lines[line.name] += ms
                events[line.name] += 1
                kernels[(line.name, event.name)] += ms
                counts[(line.name, event.name)] += 1
    return {
        "lines": dict(lines.most_common()),
        "events": {name: n // calls for name, n in events.most_common()},
        "top": [
            {"line": ln, "name": name, "ms": ms, "count": counts[(ln, name)] // calls}
            for (ln, name), ms in kernels.most_common(top)
        ],
    }
