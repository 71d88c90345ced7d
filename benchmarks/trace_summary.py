"""Device time per kernel from a jax.profiler trace (used by step_profile.py and infer_latency.py), and kernels
counted in compiled HLO text with a bytes / FLOPs / launch-cost model of their time (gpu_kernel_count.py,
step_profile.py)."""

from __future__ import annotations

import collections
import math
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
    "top": [{"line", "name", "ms", "count"}], "concurrency": {device: ratio}}, all per call (divided by calls);
    busy ms well under the call's wall-clock time means the device waits on launches. "kinds" sums every kernel by
    `kernel_kind`. "concurrency" is a device's summed kernel time over the time at least one of its kernels ran
    (`covered_ns`): 1.0 when kernels ran one at a time, more when they overlapped. It tests overlap whatever stream
    lines the profiler gives a CUDA graph's kernels.
    """
    with tempfile.TemporaryDirectory(prefix="dp_jax_trace_") as trace_dir:
        with jax.profiler.trace(trace_dir):
            for _ in range(calls):
                jax.block_until_ready(run())
        (path,) = Path(trace_dir).rglob("*.xplane.pb")
        profile = jax.profiler.ProfileData.from_file(str(path))  # read into memory
    lines, events, kernels, counts = (collections.Counter() for _ in range(4))
    concurrency = {}
    for plane in profile.planes:
        if not plane.name.startswith("/device:"):
            continue
        spans = []
        for line in plane.lines:
            for event in line.events:
                ms = event.duration_ns / 1e6 / calls
                lines[line.name] += ms
                events[line.name] += 1
                kernels[(line.name, event.name)] += ms
                counts[(line.name, event.name)] += 1
                spans.append((event.start_ns, event.end_ns))
        if spans:
            concurrency[plane.name] = sum(end - start for start, end in spans) / max(covered_ns(spans), 1e-9)
    return {
        "lines": dict(lines.most_common()),
        "events": {name: n // calls for name, n in events.most_common()},
        "kinds": kinds_summary(kernels, counts, calls),
        "top": [
            {"line": ln, "name": name, "ms": ms, "count": counts[(ln, name)] // calls}
            for (ln, name), ms in kernels.most_common(top)
        ],
        "concurrency": concurrency,
    }


def covered_ns(spans) -> float:
    """Time covered by at least one of the (start_ns, end_ns) spans, overlaps counted once."""
    covered, reach = 0.0, -math.inf
    for start, end in sorted(spans):
        if end > reach:
            covered += end - max(start, reach)
            reach = end
    return covered


def kinds_summary(kernels: dict, counts: dict, calls: int) -> dict:
    """{(line, name): ms} and {(line, name): launches over all calls} -> {kind: {"ms", "count"}} per call."""
    kinds = collections.defaultdict(lambda: {"ms": 0.0, "count": 0})
    for (line, name), ms in kernels.items():
        kind = kinds[kernel_kind(name)]
        kind["ms"] += ms
        kind["count"] += counts[(line, name)] // calls
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]["ms"]))


def kinds_line(summary: dict) -> str:
    """One printable line of a trace_summary's kinds and concurrency: 'matmul 3.72 ms x454 | reduction 0.42 ms x304 |
    ... | concurrency 1.00'."""
    parts = [f"{kind} {v['ms']:.2f} ms x{v['count']}" for kind, v in summary["kinds"].items()]
    parts += [f"concurrency {c:.2f}" for c in summary.get("concurrency", {}).values()]
    return " | ".join(parts)


_ELEMENT_BYTES = {
    "pred": 1,
    "s8": 1,
    "u8": 1,
    "bf16": 2,
    "f16": 2,
    "f32": 4,
    "s32": 4,
    "u32": 4,
    "s64": 8,
    "f64": 8,
}
_INSTRUCTION = re.compile(r"\s*(?:ROOT )?%?([\w.\-]+) = (\([^=]*?\)|\S+) ([a-z][\w\-]*)\((.*)")
# Ops that may stand between a fused parameter and the slice that reads it.
_PASS_THROUGH = ("convert", "bitcast", "reshape", "copy")


def type_bytes(hlo_type: str, elements: bool = False) -> int:
    """Bytes of an HLO type: 'bf16[64,16]{1,0}' -> 2048 (elements=True: 1024); a tuple type sums its elements; token
    and opaque -> 0."""
    total = 0
    for dtype, dims in re.findall(r"\b(" + "|".join(_ELEMENT_BYTES) + r")\[([\d,]*)\]", hlo_type):
        total += (1 if elements else _ELEMENT_BYTES[dtype]) * math.prod(int(d) for d in dims.split(",") if d)
    return total


def _instructions(lines: list[str]):
    """(name, type, op, operand names, line) of each instruction line of one computation."""
    for line in lines:
        line = re.sub(r"/\*.*?\*/", "", line)  # tuple types carry /*index=5*/ comments
        match = _INSTRUCTION.match(line)
        if match:
            name, hlo_type, op, rest = match.groups()
            yield name, hlo_type, op, re.findall(r"%([\w.\-]+)", rest.split(")")[0]), line


def _sliced_parameter_bytes(lines: list[str]) -> dict[int, int]:
    """Parameter number -> bytes read, for each parameter of a fused computation that is read only through slices or
    gathers (possibly after converts, bitcasts or reshapes): a fusion reads those elements alone, not the whole
    operand."""
    parameters, uses = {}, collections.defaultdict(list)
    for name, hlo_type, op, operands, line in _instructions(lines):
        if op == "parameter":
            number = int(re.search(r"parameter\((\d+)\)", line).group(1))
            parameters[name] = (number, type_bytes(hlo_type), type_bytes(hlo_type, elements=True))
        for position, operand in enumerate(operands):
            uses[operand].append((op, position, type_bytes(hlo_type, elements=True), name))

    def elements_read(name: str) -> int | None:
        total = 0
        for op, position, elements, user in uses[name] or [("none", 0, 0, "")]:
            if op in ("slice", "dynamic-slice") or (op == "gather" and position == 0):
                part = elements
            elif op in _PASS_THROUGH:
                part = elements_read(user)
            else:
                return None
            if part is None:
                return None
            total += part
        return total

    return {
        number: nbytes * min(elements, size) // max(size, 1)
        for name, (number, nbytes, size) in parameters.items()
        if (elements := elements_read(name)) is not None
    }


def _dot_flops(lines: list[str]) -> int:
    """Multiply-add FLOPs (2 per MAC) of the dots in a fused computation: 2 x output elements x contracted size."""
    types, flops = {}, 0
    for name, hlo_type, op, operands, line in _instructions(lines):
        types[name] = hlo_type
        if op == "dot":
            lhs_dims = [int(d) for d in re.search(r"\[([\d,]*)\]", types[operands[0]]).group(1).split(",") if d]
            contracting = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line).group(1)
            depth = math.prod(lhs_dims[int(c)] for c in contracting.split(",") if c)
            flops += 2 * type_bytes(hlo_type, elements=True) * depth
    return flops


def _computations(hlo: str) -> tuple[dict[str, list[str]], str]:
    """Optimized HLO text -> ({computation name: its instruction lines}, the entry computation's name)."""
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
    return bodies, entry


def _cublas_flops(line: str, out_type: str, lhs_type: str) -> int:
    """FLOPs of a cuBLAS GEMM custom call (2 per MAC) from its gemm_backend_config: 2 x the result's elements (the
    first element of its (result, workspace) tuple) x the lhs's contracted size; 0 without a config."""
    contracting = re.search(r'"lhs_contracting_dimensions":\[([^\]]*)\]', line)
    shapes = [re.search(r"\[([\d,]*)\]", t) for t in (out_type, lhs_type)]
    if contracting is None or None in shapes:
        return 0
    out_dims, lhs_dims = ([int(d) for d in m.group(1).split(",") if d] for m in shapes)
    depth = math.prod(lhs_dims[int(c.strip('"'))] for c in contracting.group(1).split(",") if c)
    return 2 * math.prod(out_dims) * depth


def count_kernels(hlo: str) -> dict:
    """Launches in optimized HLO text: fusions (by name stem), custom calls (by target) and copies in the entry
    computation and in while/conditional/call bodies; fused computations are one launch each, loop bodies count
    once. Also a model of what each launch moves and computes: bytes = every operand read whole (only its slices or
    gathered rows where the fusion reads it only that way) plus the output written, caches ignored; FLOPs = the
    dots inside fusions and the cuBLAS GEMM calls (other library calls, such as cuDNN convolutions, count 0).

    Returns {"kernels": n, "by_kind": {kind: n}, "bytes": total, "flops": total,
    "launches": [(kind, bytes, flops) of each launch], "by_name": {instruction name: {"bytes", "flops", "type",
    "operand_types"}} (the name as the instruction's, e.g. "input_reduce_fusion.22")}.
    """
    bodies, entry = _computations(hlo)
    kinds, launches, by_name = collections.Counter(), [], {}
    seen, todo = set(), [entry]
    while todo:
        comp = todo.pop()
        if comp in seen:
            continue
        seen.add(comp)
        sizes, types = {}, {}
        for name, hlo_type, op, operands, line in _instructions(bodies.get(comp, [])):
            sizes[name], types[name] = type_bytes(hlo_type), hlo_type
            if op == "fusion":
                kind = "fusion:" + re.sub(r"(\.\d+)+$", "", name)
                fused = bodies.get(re.search(r"calls=%?([\w.\-]+)", line).group(1), [])
                sliced, flops = _sliced_parameter_bytes(fused), _dot_flops(fused)
            elif op == "custom-call":
                kind = "custom-call:" + re.search(r'custom_call_target="([^"]+)"', line).group(1)
                is_gemm = "cublas" in kind and operands
                sliced, flops = {}, _cublas_flops(line, hlo_type, types.get(operands[0], "")) if is_gemm else 0
            elif op == "copy":
                kind, sliced, flops = "copy", {}, 0
            else:
                if op in ("while", "conditional", "call"):
                    todo += re.findall(r"(?:body|condition|to_apply)=%?([\w.\-]+)", line)
                    if "branch_computations=" in line:
                        todo += re.findall(r"%([\w.\-]+)", line.split("branch_computations=")[1].split("}")[0])
                continue
            nbytes = sizes[name] + sum(sliced.get(i, sizes.get(operand, 0)) for i, operand in enumerate(operands))
            kinds[kind] += 1
            launches.append((kind, nbytes, flops))
            operand_types = [types.get(operand, "?") for operand in operands]
            by_name[name] = {"bytes": nbytes, "flops": flops, "type": hlo_type, "operand_types": operand_types}
    return {
        "kernels": sum(kinds.values()),
        "by_kind": dict(kinds.most_common()),
        "bytes": sum(nbytes for _, nbytes, _ in launches),
        "flops": sum(flops for _, _, flops in launches),
        "launches": launches,
        "by_name": by_name,
    }


def top_kernels(summary: dict, hlo: str) -> list[dict]:
    """trace_summary's top kernels beside what the optimized HLO they came from says each launch moves.

    XLA names a kernel after its instruction with '.' as '_' (HLO "input_reduce_fusion.22" runs as
    "input_reduce_fusion_22"); library kernels (cuBLAS, cuDNN) carry their own names and get no HLO entry. Returns one
    dict per top kernel: "name", "us" per launch, "count" launches per call and, where the name is found, the
    output "type", "operand_types", modeled "bytes" per launch and the "gb_per_s" that time achieves.
    """
    by_kernel_name = {name.replace(".", "_"): info for name, info in count_kernels(hlo)["by_name"].items()}
    rows = []
    for kernel in summary["top"]:
        us = kernel["ms"] / max(kernel["count"], 1) * 1e3
        row = {"name": kernel["name"], "us": us, "count": kernel["count"]}
        info = by_kernel_name.get(kernel["name"])
        if info is not None:
            row.update(info, gb_per_s=info["bytes"] / (us * 1e-6) / 1e9 if us > 0 else None)
        rows.append(row)
    return rows


# The model's H100: copy bandwidth and bf16 matrix rate as the performance issue states them (B/s, FLOP/s), and
# ~4 us per launch: small kernels ran 2-3 us with ~1.4 us between them in session 7's traces (NOTES.md).
MODEL = {"bytes_per_s": 3.0e12, "flops_per_s": 790e12, "launch_s": 4e-6}


def _launch_seconds(nbytes: int, flops: int) -> float:
    """The model's time of one launch: the longest of its bytes, its FLOPs and the launch cost."""
    return max(nbytes / MODEL["bytes_per_s"], flops / MODEL["flops_per_s"], MODEL["launch_s"])


def kernel_model(hlo: str) -> dict:
    """count_kernels' launch counts of optimized HLO text plus the model's figures: total GB and TFLOP, modeled ms
    (each launch the longest of bytes / bandwidth, FLOPs / rate and the launch cost), how many launches cost only
    the launch time, and the modeled ms of the 8 costliest kinds."""
    counted = count_kernels(hlo)
    by_kind = collections.Counter()
    at_floor = 0
    for kind, nbytes, flops in counted["launches"]:
        seconds = _launch_seconds(nbytes, flops)
        by_kind[kind] += seconds * 1e3
        at_floor += seconds == MODEL["launch_s"]
    return {
        "kernels": counted["kernels"],
        "by_kind": counted["by_kind"],
        "gb": counted["bytes"] / 1e9,
        "tflop": counted["flops"] / 1e12,
        "modeled_ms": sum(by_kind.values()),
        "launches_at_launch_cost": at_floor,
        "modeled_ms_by_kind": dict(by_kind.most_common(8)),
    }


def buffer_accesses(assignment: str, values: str) -> dict:
    """The bytes each instruction reads and writes, from XLA's buffer-assignment dumps (`xla_dump_to`'s
    `*-buffer-assignment.txt` and `*-buffer-assignment-values.txt` texts).

    Returns {"reads": {name: [(allocation, start, end)]}, "writes": {name: [...]}}: "reads" lists the slices of every
    value that `name` holds (an instruction, a get-tuple-element or bitcast of one, ...), what an instruction
    taking `name` as operand reads; "writes" the slices of the values `name` defines. Constant and thread-local
    allocations are left out: nothing on the device writes them."""
    slices, allocation, skip = {}, None, False
    for line in assignment.splitlines():
        if m := re.match(r"allocation (\d+): size \d+, (.*)", line):
            allocation, skip = int(m.group(1)), "constant" in m.group(2) or "thread-local" in m.group(2)
        elif (m := re.match(r"\s*value: <(\d+) \S+ @\d+> \(size=(\d+),offset=(\d+)\)", line)) and not skip:
            start = int(m.group(3))
            slices[int(m.group(1))] = (allocation, start, start + int(m.group(2)))
    reads, writes = collections.defaultdict(list), collections.defaultdict(list)
    value, in_positions = None, False
    for line in values.splitlines():
        if m := re.match(r"<(\d+) (\S+) @\d+>", line):
            value, in_positions = int(m.group(1)), False
            if value in slices:
                writes[re.sub(r"\{.*\}$", "", m.group(2))].append(slices[value])
        elif line.startswith(" positions:"):
            in_positions = True
        elif not line.startswith("  "):
            in_positions = False
        elif in_positions and value in slices:
            reads[line.split()[0]].append(slices[value])
    return {"reads": dict(reads), "writes": dict(writes)}


def critical_path(hlo: str, buffers: dict | None = None) -> dict:
    """The model's launch times (kernel_model's) summed in program order, and along the longest chain of data and
    control dependencies: the entry computation as a graph whose kernels start once their operands are ready, as a
    CUDA graph with dependency-only edges would run them. Every resource is taken as unlimited (SMs, bandwidth), so
    the chain is a bound no concurrent schedule of these kernels beats under the model. A while, call or
    conditional costs its bodies' own chains (a loop body once; a conditional its longest branch).

    buffers (`buffer_accesses` of the same compilation) adds the edges that buffer reuse makes: a kernel also waits
    for every earlier kernel of its computation that touched overlapping bytes of an allocation, where either of the
    two writes. XLA's concurrent command buffers derive their edges from such buffer conflicts.

    Returns {"serial_ms", "critical_path_ms", "concurrency_bound": serial / critical path}."""
    bodies, entry = _computations(hlo)
    launch_ms = {
        name: _launch_seconds(info["bytes"], info["flops"]) * 1e3
        for name, info in count_kernels(hlo)["by_name"].items()
    }

    def conflicts_start(name: str, operands: list[str], touched: dict, finish: dict) -> float:
        """When every earlier kernel that conflicts with this one's reads and writes is done; records its own."""
        accesses = [(s, False) for o in operands for s in buffers["reads"].get(o, [])]
        accesses += [(s, True) for s in buffers["writes"].get(name, [])]
        start = max(
            (finish[other] for (a, lo, hi), w in accesses for olo, ohi, other, ow in touched[a]
             if olo < hi and lo < ohi and (w or ow)),
            default=0.0,
        )  # fmt: skip
        for (a, lo, hi), w in accesses:
            touched[a].append((lo, hi, name, w))
        return start

    def chain(comp: str) -> float:
        finish, touched = {}, collections.defaultdict(list)
        for name, _, op, operands, line in _instructions(bodies.get(comp, [])):
            control = re.search(r"control-predecessors=\{([^}]*)\}", line)
            deps = operands + (re.findall(r"%([\w.\-]+)", control.group(1)) if control else [])
            start = max((finish[d] for d in deps if d in finish), default=0.0)
            if buffers is not None and name in launch_ms:
                start = max(start, conflicts_start(name, operands, touched, finish))
            if op == "while":
                cost = sum(chain(c) for c in re.findall(r"(?:body|condition)=%?([\w.\-]+)", line))
            elif op == "call":
                cost = chain(re.search(r"to_apply=%?([\w.\-]+)", line).group(1))
            elif op == "conditional":
                branches = line.split("branch_computations=")[1].split("}")[0]
                cost = max(chain(c) for c in re.findall(r"%([\w.\-]+)", branches))
            else:
                cost = launch_ms.get(name, 0.0)
            finish[name] = start + cost
        return max(finish.values(), default=0.0)

    serial = sum(launch_ms.values())
    longest = chain(entry)
    return {
        "serial_ms": serial,
        "critical_path_ms": longest,
        "concurrency_bound": serial / longest if longest else None,
    }
