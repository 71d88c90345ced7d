#!/bin/bash
# One device call (~3 min): the exported two-view latency (bf16 DDIM 16 at 96x96, unroll 1) with a kernel trace,
# with XLA's default GEMMs and with cuBLAS for all of them, and from the patched tree in .ab if there is one.
# Carry: .whl_min (.ab too if present; benchmarks/GPU.md says how to make it).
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
if [ -d .ab ]; then  # A/B: the same latency run from a patched copy of the tree (benchmarks/GPU.md says how to make it)
  echo "=== latency of .ab at $SECONDS s"
  timeout 75 python .ab/benchmarks/infer_latency.py $A --out=$OUT/lat_ab.json 2>&1 | grep -v -i warn \
    | grep "p50\|ms x\|stream\|Error"
fi
echo "done at $SECONDS s"
