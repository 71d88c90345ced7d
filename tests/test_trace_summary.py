"""benchmarks/trace_summary.py: kernel names from real H100 traces sorted into kinds, and the per-kind sums."""

import pytest

from benchmarks.trace_summary import covered_ns, kernel_kind, kinds_line, kinds_summary


@pytest.mark.parametrize(
    "name, kind",
    [
        ("gemm_fusion_dot_63", "matmul"),
        ("sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc_tilesize64x64x64_cudnn", "matmul"),
        ("nvjet_sm90_tst_64x8_64x16_4x1_v_bz_splitK_TNT", "matmul"),
        ("void cublasLt::splitKreduce_kernel<32, 16, int, float>", "matmul"),
        ("input_reduce_fusion_22", "reduction"),
        ("input_add_reduce_fusion_3", "reduction"),
        ("loop_convert_fusion_4", "elementwise"),  # a dtype convert, not a convolution
        ("wrapped_convert_10", "elementwise"),
        ("loop_concatenate_fusion_11", "elementwise"),
        ("Memcpy HtoD (Pinned to Device)", "copy"),
        ("some_custom_kernel", "other"),
    ],
)
def test_kernel_kind(name, kind):
    assert kernel_kind(name) == kind


def test_kinds_summary_sums_time_and_launches_per_call_over_streams():
    kernels = {
        ("s1", "gemm_fusion_dot_1"): 2.0,
        ("s2", "gemm_fusion_dot_1"): 1.0,
        ("s1", "input_reduce_fusion"): 0.5,
    }
    counts = {("s1", "gemm_fusion_dot_1"): 8, ("s2", "gemm_fusion_dot_1"): 4, ("s1", "input_reduce_fusion"): 2}
    kinds = kinds_summary(kernels, counts, calls=2)
    assert list(kinds) == ["matmul", "reduction"]  # most time first
    assert kinds["matmul"] == {"ms": 3.0, "count": 6} and kinds["reduction"] == {"ms": 0.5, "count": 1}


@pytest.mark.parametrize(
    "spans, covered",
    [
        ([(0, 10), (20, 25)], 15),  # one at a time, with a gap
        ([(0, 10), (5, 12), (2, 4)], 12),  # overlapping and nested
        ([(20, 30), (0, 10), (10, 20)], 30),  # unsorted, touching
        ([], 0),
    ],
)
def test_covered_ns_counts_overlapping_time_once(spans, covered):
    assert covered_ns(spans) == covered


def test_kinds_line_reports_each_devices_concurrency():
    summary = {"kinds": {"matmul": {"ms": 1.5, "count": 3}}, "concurrency": {"/device:GPU:0": 1.25}}
    assert kinds_line(summary) == "matmul 1.50 ms x3 | concurrency 1.25"


HLO = """HloModule m

%fused_add (p0: f32[4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  ROOT %add = f32[4]{0} add(%p0, %p0)
}

%body (s: (f32[4], s32[])) -> (f32[4], s32[]) {
  %s = (f32[4]{0}, s32[]) parameter(0)
  %x = f32[4]{0} get-tuple-element(%s), index=0
  %loop_add_fusion.3 = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_add
  %cc = f32[4]{0} custom-call(%loop_add_fusion.3), custom_call_target="__cublas$lt$matmul"
  %i = s32[] get-tuple-element(%s), index=1
  ROOT %t = (f32[4]{0}, s32[]) tuple(%cc, %i)
}

%cond (s: (f32[4], s32[])) -> pred[] {
  %s = (f32[4]{0}, s32[]) parameter(0)
  ROOT %p = pred[] constant(true)
}

ENTRY %main (a: f32[4]) -> (f32[4], f32[4]) {
  %a = f32[4]{0} parameter(0)
  %loop_add_fusion = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_add
  %multi = (f32[4]{0}, f32[4]{0}) fusion(%a), kind=kLoop, calls=%fused_add
  %c = f32[4]{0} copy(%a)
  %z = s32[] constant(0)
  %init = (f32[4]{0}, s32[]) tuple(%c, %z)
  %w = (f32[4]{0}, s32[]) while(%init), condition=%cond, body=%body
  ROOT %out = (f32[4]{0}, f32[4]{0}) tuple(%loop_add_fusion, %c)
}
"""


def test_gpu_kernel_count_walks_loop_bodies_once_and_not_fused_computations():
    from benchmarks.trace_summary import count_kernels

    counted = count_kernels(HLO)
    assert counted["by_kind"] == {
        "fusion:loop_add_fusion": 2,  # one in the entry, one in the loop body (counted once)
        "fusion:multi": 1,  # a tuple-shaped (multi-output) fusion
        "custom-call:__cublas$lt$matmul": 1,
        "copy": 1,
    }
    assert counted["kernels"] == 5


def test_gpu_kernel_count_bytes_count_outputs_operands_and_only_the_slices_a_fusion_reads():
    from benchmarks.trace_summary import count_kernels, type_bytes

    assert type_bytes("(bf16[64,16]{1,0}, f32[3]{0})") == 64 * 16 * 2 + 12
    assert type_bytes("bf16[64,16]{1,0}", elements=True) == 1024
    # The 176 bytes of HLO above: every launch reads its f32[4] operand (16 B) and writes f32[4] (16 B), the
    # multi-output fusion two of them.
    assert count_kernels(HLO)["bytes"] == 5 * 32 + 16
    sliced = """HloModule s

%fused_slice (p0: f32[1000], p1: bf16[8]) -> bf16[8] {
  %p0 = f32[1000]{0} parameter(0)
  %cv = bf16[1000]{0} convert(%p0)
  %sl = bf16[8]{0} slice(%cv), slice={[10:18]}
  %p1 = bf16[8]{0} parameter(1)
  ROOT %add = bf16[8]{0} add(%sl, %p1)
}

ENTRY %main (a: f32[1000], b: bf16[8]) -> bf16[8] {
  %a = f32[1000]{0} parameter(0)
  %b = bf16[8]{0} parameter(1)
  ROOT %loop_add_fusion = bf16[8]{0} fusion(%a, %b), kind=kLoop, calls=%fused_slice
}
"""
    counted = count_kernels(sliced)
    # 8 f32 elements of the flat parameter (32 B, not its 4000), the whole bf16[8] (16 B), the output (16 B).
    assert [nbytes for _, nbytes, _ in counted["launches"]] == [32 + 16 + 16]
    assert counted["launches"] == [("fusion:loop_add_fusion", 64, 0)]


def test_top_kernels_match_trace_names_to_hlo_instructions_and_give_the_achieved_bandwidth():
    from benchmarks.trace_summary import top_kernels

    summary = {
        "top": [
            # the loop body's loop_add_fusion.3, then a library kernel (no HLO entry)
            {"line": "s", "name": "loop_add_fusion_3", "ms": 0.008, "count": 4},
            {"line": "s", "name": "nvjet_sm90_tst_128x128", "ms": 0.5, "count": 2},
        ]
    }
    fusion, library = top_kernels(summary, HLO)
    assert fusion["us"] == pytest.approx(2.0) and fusion["count"] == 4
    assert fusion["type"] == "f32[4]{0}" and fusion["operand_types"] == ["f32[4]{0}"]
    assert fusion["bytes"] == 32 and fusion["gb_per_s"] == pytest.approx(32 / 2e-6 / 1e9)
    assert library == {"name": "nvjet_sm90_tst_128x128", "us": pytest.approx(250.0), "count": 2}


def test_kernel_model_takes_the_longest_of_bytes_flops_and_launch_cost_per_launch():
    from benchmarks.trace_summary import MODEL, kernel_model

    gemm = """HloModule g

%gemm (p0: bf16[1024,4096], p1: bf16[4096,4096]) -> bf16[1024,4096] {
  %p0 = bf16[1024,4096]{1,0} parameter(0)
  %p1 = bf16[4096,4096]{1,0} parameter(1)
  ROOT %d = bf16[1024,4096]{1,0} dot(%p0, %p1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

ENTRY %main (a: bf16[1024,4096], w: bf16[4096,4096]) -> bf16[1024,4096] {
  %a = bf16[1024,4096]{1,0} parameter(0)
  %w = bf16[4096,4096]{1,0} parameter(1)
  ROOT %gemm_fusion_dot = bf16[1024,4096]{1,0} fusion(%a, %w), kind=kCustom, calls=%gemm
}
"""
    modeled = kernel_model(gemm)
    flops = 2 * 1024 * 4096 * 4096
    nbytes = 2 * (2 * 1024 * 4096 + 4096 * 4096)
    assert modeled["tflop"] == flops / 1e12 and modeled["gb"] == nbytes / 1e9
    expected = max(flops / MODEL["flops_per_s"], nbytes / MODEL["bytes_per_s"], MODEL["launch_s"]) * 1e3
    assert flops / MODEL["flops_per_s"] > nbytes / MODEL["bytes_per_s"]  # this GEMM is compute bound
    assert abs(modeled["modeled_ms"] - expected) < 1e-12 and modeled["launches_at_launch_cost"] == 0
    # The 5 tiny launches of HLO above each cost the launch time alone.
    tiny = kernel_model(HLO)
    assert tiny["launches_at_launch_cost"] == 5
    assert abs(tiny["modeled_ms"] - 5 * MODEL["launch_s"] * 1e3) < 1e-12


def test_cublas_gemm_calls_count_their_flops_from_the_backend_config():
    from benchmarks.trace_summary import count_kernels

    gemm = """HloModule c

ENTRY %main (a: bf16[8,64,32], b: bf16[8,16,64]) -> (f32[8,32,16], s8[1024]) {
  %a = bf16[8,64,32]{2,1,0} parameter(0)
  %b = bf16[8,16,64]{2,1,0} parameter(1)
  ROOT %custom-call.2 = (f32[8,32,16]{2,1,0}, s8[1024]{0}) custom-call(%a, %b), custom_call_target="__cublas$lt$matmul", backend_config={"gemm_backend_config":{"dot_dimension_numbers":{"lhs_contracting_dimensions":["1"],"rhs_contracting_dimensions":["2"],"lhs_batch_dimensions":["0"],"rhs_batch_dimensions":["0"]}}}
}
"""
    # 8 batches of a (32 x 64) @ (64 x 16) product: 2 FLOPs a multiply-add.
    assert count_kernels(gemm)["flops"] == 2 * 8 * 32 * 16 * 64
    assert count_kernels(HLO)["flops"] == 0  # a cuBLAS call without a backend config counts none


def test_critical_path_follows_the_longest_dependency_chain_not_the_program_order():
    from benchmarks.trace_summary import MODEL, critical_path

    # Two independent branches from %a: a 3-launch chain (x1 -> x2 -> x3) and one big elementwise launch (%big,
    # 48 MB of bytes), joined by %join; %after waits on %x1 only through a control edge.
    big = 6_000_000  # f32 elements: 24 MB read + 24 MB written
    chain_hlo = f"""HloModule p

%f (p0: f32[4]) -> f32[4] {{
  %p0 = f32[4]{{0}} parameter(0)
  ROOT %n = f32[4]{{0}} negate(%p0)
}}

%g (p0: f32[{big}]) -> f32[{big}] {{
  %p0 = f32[{big}]{{0}} parameter(0)
  ROOT %n = f32[{big}]{{0}} negate(%p0)
}}

%h (p0: f32[4], p1: f32[{big}]) -> f32[4] {{
  %p0 = f32[4]{{0}} parameter(0)
  %p1 = f32[{big}]{{0}} parameter(1)
  ROOT %n = f32[4]{{0}} negate(%p0)
}}

ENTRY %main (a: f32[4], b: f32[{big}]) -> f32[4] {{
  %a = f32[4]{{0}} parameter(0)
  %b = f32[{big}]{{0}} parameter(1)
  %x1 = f32[4]{{0}} fusion(%a), kind=kLoop, calls=%f
  %big = f32[{big}]{{0}} fusion(%b), kind=kLoop, calls=%g
  %x2 = f32[4]{{0}} fusion(%x1), kind=kLoop, calls=%f
  %x3 = f32[4]{{0}} fusion(%x2), kind=kLoop, calls=%f
  %join = f32[4]{{0}} fusion(%x3, %big), kind=kLoop, calls=%h
  ROOT %after = f32[4]{{0}} fusion(%a), kind=kLoop, calls=%f, control-predecessors={{%join}}
}}
"""
    launch, big_ms = MODEL["launch_s"] * 1e3, 2 * 4 * big / MODEL["bytes_per_s"] * 1e3
    assert big_ms > 3 * launch  # the big launch, not the 3-launch chain, is the longer branch
    result = critical_path(chain_hlo)
    # join reads the big operand (24 MB) too, so it is bytes-bound as well.
    join_ms = (16 + 4 * big + 16) / MODEL["bytes_per_s"] * 1e3
    assert result["serial_ms"] == pytest.approx(4 * launch + big_ms + join_ms)
    assert result["critical_path_ms"] == pytest.approx(big_ms + join_ms + launch)  # big, join, then after
    assert result["concurrency_bound"] == pytest.approx(result["serial_ms"] / result["critical_path_ms"])
    # HLO above: the loop waits on the copy, and its body's two launches run in a chain: 3 of its 5 launches.
    looped = critical_path(HLO)
    assert looped["critical_path_ms"] == pytest.approx(3 * launch)
    assert looped["serial_ms"] == pytest.approx(5 * launch)


def test_critical_path_with_buffers_waits_for_the_kernels_whose_bytes_a_launch_reuses():
    from benchmarks.trace_summary import MODEL, buffer_accesses, critical_path

    # x1 -> y is one chain, z (from b) another; z's output reuses x1's bytes after y has read them (a write after
    # a read), so with the buffers z must wait for y. The parameters' allocations are only read, and the
    # constant's allocation is left out.
    hlo = """HloModule b

%f (p0: f32[4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%p0)
}

ENTRY %main (a: f32[4], b: f32[4]) -> (f32[4], f32[4]) {
  %a = f32[4]{0} parameter(0)
  %b = f32[4]{0} parameter(1)
  %x1 = f32[4]{0} fusion(%a), kind=kLoop, calls=%f
  %y = f32[4]{0} fusion(%x1), kind=kLoop, calls=%f
  %z = f32[4]{0} fusion(%b), kind=kLoop, calls=%f
  ROOT %t = (f32[4]{0}, f32[4]{0}) tuple(%y, %z)
}
"""
    assignment = """BufferAssignment:
allocation 0: size 16, parameter 0, shape |f32[4]| at ShapeIndex {}:
 value: <1 a @0> (size=16,offset=0): f32[4]{0}
allocation 1: size 16, parameter 1, shape |f32[4]| at ShapeIndex {}:
 value: <2 b @0> (size=16,offset=0): f32[4]{0}
allocation 2: size 4, constant:
 value: <6 c @0> (size=4,offset=0): f32[]
allocation 3: size 32, preallocated-temp:
 value: <3 x1 @0> (size=16,offset=0): f32[4]{0}
 value: <4 y @0> (size=16,offset=16): f32[4]{0}
 value: <5 z @0> (size=16,offset=0): f32[4]{0}
"""
    values = "".join(
        f"<{i} {name} @0>\n positions:\n  {name}\n uses:\n  t, operand 0\n from instruction: %{name} = ...\n"
        for i, name in ((1, "a"), (2, "b"), (6, "c"), (3, "x1"), (4, "y"), (5, "z"))
    )
    buffers = buffer_accesses(assignment, values)
    assert buffers["writes"]["z"] == [(3, 0, 16)] and buffers["reads"]["x1"] == [(3, 0, 16)]
    assert "c" not in buffers["writes"] and "c" not in buffers["reads"]
    launch = MODEL["launch_s"] * 1e3
    assert critical_path(hlo)["critical_path_ms"] == pytest.approx(2 * launch)  # x1 -> y beside z
    assert critical_path(hlo, buffers)["critical_path_ms"] == pytest.approx(3 * launch)  # x1 -> y -> z
