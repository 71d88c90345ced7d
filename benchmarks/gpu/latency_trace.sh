#!/bin/bash
# One device call (~3 min): the exported two-view latency (bf16 DDIM 16 at 96x96, unroll 1) with a kernel trace,
# with XLA's default GEMMs and with cuBLAS for all of them, then from each patched tree .ab/<name>/ there is.
# Carry: .whl_min .ab (benchmarks/GPU.md says how to make a tree there). At most 8 files come back: 6 trees.
# Usage: bash benchmarks/gpu/latency_trace.sh SHA
SHA=$1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
A="--samplers=ddim16 --dtypes=bfloat16 --calls=200 --throughput_batch=0 --sizes=96x96 --unrolls=1 --trace --commit=$SHA"
for FLAGS in "" "--xla_gpu_enable_triton_gemm=false"; do  # XLA's Triton GEMMs, then cuBLAS for every GEMM
  echo "=== latency at $SECONDS s, XLA_FLAGS=$FLAGS"
  XLA_FLAGS=$FLAGS timeout 75 python benchmarks/infer_latency.py $A --out=$OUT/lat${FLAGS:+_cublas}.json 2>&1 \
    | grep -v -i warn | grep "p50\|ms x\|stream\|Error"
done
for tree in .ab/*/; do  # A/B: the same run from each patched copy of the tree (benchmarks/GPU.md says how to make one)
  [ -f $tree/benchmarks/infer_latency.py ] || continue
  name=$(basename $tree); echo "=== latency of .ab/$name at $SECONDS s"
  timeout 75 python $tree/benchmarks/infer_latency.py $A --out=$OUT/lat_ab_$name.json 2>&1 | grep -v -i warn \
    | grep "p50\|ms x\|stream\|Error"
done
echo "done at $SECONDS s"
