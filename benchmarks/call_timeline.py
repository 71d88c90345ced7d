r"""Where the wall time of one exported batch-1 call goes: host phases, host trace events, and the GPU's gaps.

  python benchmarks/call_timeline.py [--samplers=ddim1,ddim16] [--calls=200] [--out=timeline.json] [--commit=SHA]

Why: on an H200 the two-view DDIM-1 call took 3.51 ms of wall time for 0.93 ms of GPU work, and on an H100 8.07 ms
for 1.35 ms (benchmarks/NOTES.md, sessions 39-40), while a jitted call costs only ~1.4 us per argument
(dispatch_overhead.py). This splits one call of the bf16 two-view 96x96 policy (infer_latency.py's, fresh weights,
pack "none", --encoder_conv_impl's ResNets, --obs_transfer's transfer) four ways, p50 ms over --calls calls each:

- "phases": the runtime's argument check; the call's return (asynchronous dispatch) with the observations already
  on the device; the wait until its result is in pinned host memory (the runtime's default output); and whole
  calls host to host with numpy observations (as a robot host calls it) and with device-resident ones (the rest of
  which is handing the actions to numpy).
- "host_events": a profile of 3 calls, every host-thread event inside the last two summed by name (ms and count
  per call): PjRt's execute, command-buffer updates, CUDA API calls.
- "gpu": per profiled call, the kernel window (first kernel start to last kernel end), the busy time inside it,
  the lead (first host event of the call to the first kernel) and the longest gaps between kernels, each with the
  kernels on either side.
"""

from __future__ import annotations

import collections
import functools
import itertools
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import flags
from two_view_policy import make_policy, p50_ms, random_obs

from dp_jax import cli, train
from dp_jax.export import write_artifact
from dp_jax.models.vision import CONV_IMPLS
from dp_jax.runtime import OBS_TRANSFERS, ExportedPolicy

_SAMPLERS = flags.DEFINE_list("samplers", ["ddim1", "ddim16"], "DDIM settings ddim<steps> to split.")
_CALLS = flags.DEFINE_integer("calls", 200, "Timed calls per phase (after 5 warm-up calls).")
_ENCODER_CONV_IMPL = flags.DEFINE_enum(
    "encoder_conv_impl", "im2col", list(CONV_IMPLS), "ResNet convolutions (dp_jax.export's encoder_conv_impl)."
)
_OBS_TRANSFER = flags.DEFINE_enum(
    "obs_transfer", "buffer", list(OBS_TRANSFERS), "How the observations travel (ExportedPolicy(obs_transfer=))."
)
_TOP = flags.DEFINE_integer("top", 40, "Host events kept per setting, the longest first.")
_OUT = flags.DEFINE_string("out", None, "JSON output path.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")


def phases(exported: ExportedPolicy, obs: dict, key: np.ndarray, calls: int) -> dict:
    """p50 ms of each part of a call (see the module docstring)."""
    args = exported._arguments(obs, key)
    compiled, weights = exported._compiled(exported._fn.call, args, to_host=True)  # as ExportedPolicy calls it
    device_args = [jax.device_put(a) for a in args[1:]]

    def dispatch_then_wait() -> tuple[float, float]:
        """(s until the call returns, s more until its result is computed); each call waits for its own result, so
        no call queues behind the last one's GPU work."""
        t0 = time.perf_counter()
        out = compiled(weights, *device_args)
        t1 = time.perf_counter()
        out.block_until_ready()
        return t1 - t0, time.perf_counter() - t1

    for _ in range(5):
        dispatch_then_wait()
    dispatch, wait = np.median([dispatch_then_wait() for _ in range(calls)], axis=0) * 1e3
    result = {"arguments_check": p50_ms(lambda: exported._arguments(obs, key), calls)}
    result.update(dispatch=float(dispatch), wait_after_dispatch=float(wait))
    result["call_numpy_obs"] = p50_ms(lambda: exported(obs, key), calls)
    result["call_device_obs"] = p50_ms(lambda: np.asarray(compiled(weights, *device_args)), calls)
    return result


def profile(run, calls: int = 3) -> list[tuple]:
    """The events of `calls` calls of run(), each call bracketed by a host TraceAnnotation 'call', as
    (device: bool, line name, event name, start ns, end ns) tuples."""
    with tempfile.TemporaryDirectory(prefix="dp_jax_timeline_") as trace_dir:
        with jax.profiler.trace(trace_dir):
            for _ in range(calls):
                with jax.profiler.TraceAnnotation("call"):
                    run()
        (path,) = Path(trace_dir).rglob("*.xplane.pb")
        planes = jax.profiler.ProfileData.from_file(str(path)).planes  # iterable once
        return [
            (plane.name.startswith("/device:"), line.name, e.name, e.start_ns, e.end_ns)
            for plane in planes for line in plane.lines for e in line.events
        ]  # fmt: skip


def host_events(events: list[tuple], top: int) -> list[dict]:
    """Host-thread events inside the profiled calls but the first (which carries the profiler's own start-up),
    summed by name: [{"name", "ms", "count"}] per call, the longest first."""
    calls = sorted((start, end) for device, _, name, start, end in events if not device and name == "call")[1:]
    ms, count = collections.Counter(), collections.Counter()
    for device, _, name, start, end in events:
        if not device and name != "call" and any(c0 <= start <= c1 for c0, c1 in calls):
            ms[name] += (end - start) / 1e6 / len(calls)
            count[name] += 1
    return [{"name": n, "ms": v, "count": count[n] / len(calls)} for n, v in ms.most_common(top)]


def gpu_timeline(events: list[tuple], gaps: int = 8) -> list[dict]:
    """Per call: its host window, kernel window, busy time, lead and longest gaps (ms; see the docstring)."""
    calls = sorted((start, end) for device, _, name, start, end in events if not device and name == "call")
    kernels = sorted(
        (start, end, name) for device, line, name, start, end in events if device and "Compute" in line
    )
    result = []
    for c0, c1 in calls:
        ks = [k for k in kernels if c0 <= k[0] <= c1]
        if not ks:
            continue
        between = sorted(
            ((b[0] - a[1], a[2], b[2], a[1] - ks[0][0]) for a, b in itertools.pairwise(ks)), reverse=True
        )[:gaps]
        result.append({
            "call_ms": (c1 - c0) / 1e6,
            "lead_ms": (ks[0][0] - c0) / 1e6,
            "kernel_window_ms": (ks[-1][1] - ks[0][0]) / 1e6,
            "tail_ms": (c1 - ks[-1][1]) / 1e6,
            "busy_ms": sum(k[1] - k[0] for k in ks) / 1e6,
            "kernels": len(ks),
            "gaps": [{"ms": g / 1e6, "after": a, "before": b, "at_ms": t / 1e6} for g, a, b, t in between],
        })  # fmt: skip
    return result


def main(argv):
    del argv
    platform = {"gpu": "cuda"}.get(jax.default_backend(), jax.default_backend())
    policy, params, obs_spec, n_obs = make_policy(
        (96, 96), "bfloat16", "im2col", "dot_sums", _ENCODER_CONV_IMPL.value
    )
    rng = np.random.default_rng(1)
    obs, key = random_obs(obs_spec, 1, n_obs, rng), np.array([1, 2], np.uint32)
    rows = []
    for setting in _SAMPLERS.value:
        if not setting.startswith("ddim"):
            raise ValueError(f"--samplers: {setting!r} is not ddim<steps>")
        with tempfile.TemporaryDirectory() as tmp:
            out = write_artifact(
                policy,
                params,
                "square",
                obs_spec,
                Path(tmp) / "policy",
                "ddim",
                int(setting[4:]),
                (platform,),
                encoder_conv_impl=_ENCODER_CONV_IMPL.value,
            )
            exported = ExportedPolicy(out, obs_transfer=_OBS_TRANSFER.value)
            row = {"sampler": setting, "phases_p50_ms": phases(exported, obs, key, _CALLS.value)}
            events = profile(functools.partial(exported, obs, key))
            row["host_events"], row["gpu"] = host_events(events, _TOP.value), gpu_timeline(events)
        rows.append(row)
        print(f"== {setting}: " + ", ".join(f"{k} {v:.3f}" for k, v in row["phases_p50_ms"].items()))
        for g in row["gpu"]:
            gaps = (f"{x['ms']:.3f}@{x['at_ms']:.2f} {x['after'][:28]}>{x['before'][:28]}" for x in g["gaps"][:4])
            print(
                f"  call {g['call_ms']:.3f} ms: lead {g['lead_ms']:.3f}, kernels {g['kernel_window_ms']:.3f} "
                f"({g['kernels']} busy {g['busy_ms']:.3f}), tail {g['tail_ms']:.3f}; gaps " + ", ".join(gaps)
            )
        for e in row["host_events"]:
            print(f"  {e['ms']:8.3f} ms x{e['count']:<6.0f} {e['name'][:100]}")
        if _OUT.value:
            train.write_json_atomic(Path(_OUT.value), {**train.provenance(_COMMIT.value), "rows": rows})


if __name__ == "__main__":
    cli.run(main)
