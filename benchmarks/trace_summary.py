"""Device time per kernel from a jax.profiler trace (used by step_profile.py and infer_latency.py), and kernels
counted in compiled HLO text (gpu_kernel_count.py)."""

from __future__ import annotations

import collections
import re
import tempfile
from pathlib import Path

import jax

# Kernel name -> kind, first match wins. XLA names its fusions after their root (gemm_fusion_dot_63,
# input_reduce_fusion_22, loop_add_fusion_12); library kernels carry the library's names (cuBLAS nvjet/cutlass,
# cuDNN xmma/cudnn).
KINDS = (
    ("matmul", re.compile(r"gemm|nvjet|cutlass|xmma|cudnn|cublas|convolution", re.IGNORECASE)),
    ("reduction", re.compile(r"reduce|softmax|norm", re.IGNORECASE)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose", re.IGNORECASE)),
    ("elementwise", re.compile(r"^(loop|input|wrapped|fusion)", re.IGNORECASE)),
)


def kernel_kind(name: str) -> str:
    """'gemm_fusion_dot_63' -> 'matmul'; 'input_reduce_fusion_3' -> 'reduction'; unknown names -> 'other'."""
    return next((kind for kind, pattern in KINDS if pattern.search(name)), "other")


def trace_summary(run, calls: int = 2, top: int = 25) -> dict:
    """Runs run() `calls` times under jax.profiler and sums device-event time per line and per kernel name.

    Returns {"lines": {line: ms}, "events": {line: kernels}, "kinds": {kind: {"ms", "count"}},
    "top": [{"line", "name", "ms", "count"}]}, all per call (divided by calls); busy ms well under the call's
    wall-clock time means the device waits on launches. "kinds" sums every kernel by `kernel_kind`.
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
        "kinds": kinds_summary(kernels, counts, calls),
        "top": [
            {"line": ln, "name": name, "ms": ms, "count": counts[(ln, name)] // calls}
            for (ln, name), ms in kernels.most_common(top)
        ],
    }


def kinds_summary(kernels: dict, counts: dict, calls: int) -> dict:
    """{(line, name): ms} and {(line, name): launches over all calls} -> {kind: {"ms", "count"}} per call."""
    kinds = collections.defaultdict(lambda: {"ms": 0.0, "count": 0})
    for (line, name), ms in kernels.items():
        kind = kinds[kernel_kind(name)]
        kind["ms"] += ms
        kind["count"] += counts[(line, name)] // calls
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]["ms"]))


def kinds_line(summary: dict) -> str:
    """One printable line of a trace_summary's kinds: 'matmul 3.72 ms x454 | reduction 0.42 ms x304 | ...'."""
    return " | ".join(f"{kind} {v['ms']:.2f} ms x{v['count']}" for kind, v in summary["kinds"].items())


def count_kernels(hlo: str) -> dict:
    """Launches in optimized HLO text: fusions (by name stem), custom calls (by target) and copies in the entry
    computation and in while/conditional/call bodies; fused computations are one launch each."""
    bodies, entry, name = {}, None, None
    for line in hlo.splitlines():
        header = re.match(r"(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if name is None and header:
            name = header.group(2)
            entry = name if header.group(1) else entry
            bodies[name] = []
        elif line == "}":
            name = None
        elif name is not None:
            bodies[name].append(line)
    kinds, seen, todo = collections.Counter(), set(), [entry]
    while todo:
        comp = todo.pop()
        if comp in seen:
            continue
        seen.add(comp)
        for line in bodies.get(comp, []):
            line = re.sub(r"/\*.*?\*/", "", line)  # tuple types carry /*index=5*/ comments
            op = re.search(r"= (?:\([^=]*\)|\S+) ([a-z][\w\-]*)\(", line)
            if not op:
                continue
            op = op.group(1)
            if op == "fusion":
                stem = re.sub(r"(\.\d+)+$", "", line.split("=")[0].split()[-1].lstrip("%"))
                kinds[f"fusion:{stem}"] += 1
            elif op == "custom-call":
                target = re.search(r'custom_call_target="([^"]+)"', line).group(1)
                kinds[f"custom-call:{target}"] += 1
            elif op == "copy":
                kinds["copy"] += 1
            elif op in ("while", "conditional", "call"):
                todo += re.findall(r"(?:body|condition|to_apply)=%?([\w.\-]+)", line)
                if "branch_computations=" in line:
                    todo += re.findall(r"%([\w.\-]+)", line.split("branch_computations=")[1].split("}")[0])
    return {"kernels": sum(kinds.values()), "by_kind": dict(kinds.most_common())}
