#!/bin/bash
# One device call (~4 min): benchmarks/unet_cuda.py (the batch-1 U-Net step on dp_jax.unet_kernels' CUDA kernels
# against XLA's step, checked against the NumPy plan); if the kernels are right, infer_latency.py's exported
# two-view DDIM-16 policy on both runtime backends (xla, unet_kernels); then the block_dot_sums reduction probe
# (session 35's probe; PROBE=0 skips it). Env: FORMATS (bf16,int8), STAGES (3), WARPS (8; 8,1 for both block shapes),
# XLA_IMPLS (im2col,shift_add), QUANTIZE (none,int8), SKIPS (SKIP masks to time the fastest row with, e.g. 1,2,4,7),
# MIN_BLOCKS (2; 8-warp blocks an SM the registers must allow, e.g. 2,3,4), SOURCES (unet_kernels.cu versions to
# time in turn, e.g. a carried .ab/base.cu and dp_jax/unet_kernels.cu), MERGE (0,1: the residual 1x1 convolutions
# in launches of their own, and merged into their blocks' first launches; 0 or 1 for one),
# LATENCY (0 skips the infer_latency part).
# A format that fails is checked again under compute-sanitizer (--check_only, JAX on the CPU).
# Carry: .whl_min. PROBE=0 skips the probe. Usage: bash benchmarks/gpu/unet_cuda.sh SHA [TARGETS]   (TARGETS: blocks per launch, default 132,264,528)
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: unet_cuda.sh SHA [TARGETS] (got SHA '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name,clocks.max.sm,clocks.max.mem --format=csv,noheader
timeout 300 python benchmarks/unet_cuda.py --targets=${2:-132,264,528} --formats=${FORMATS:-bf16,int8} \
  --stages=${STAGES:-3} --warps=${WARPS:-8} --min_blocks=${MIN_BLOCKS:-2} --merge_residuals=${MERGE:-0,1} --sources=${SOURCES:-} --xla_impls=${XLA_IMPLS:-im2col,shift_add} --skips=${SKIPS:-} --commit=$SHA --out=$OUT/unet_cuda.json 2>&1 \
  | grep -v "^ *$" | tail -150
if ! grep -q '"cuda"' $OUT/unet_cuda.json 2>/dev/null || grep -q '"error"' $OUT/unet_cuda.json; then
  echo "=== a format failed: its check under compute-sanitizer (memcheck) at $SECONDS s"
  SAN=$(command -v compute-sanitizer || ls /usr/local/cuda*/bin/compute-sanitizer 2>/dev/null | head -1)
  JAX_PLATFORMS=cpu timeout 200 $SAN --tool memcheck --print-limit 20 python benchmarks/unet_cuda.py --check_only --targets=132 \
    --formats=${FORMATS:-bf16,int8} --out=$OUT/unet_cuda_memcheck.json 2>&1 | grep -v "^ *$" | tail -80
elif [ "${LATENCY:-1}" != 0 ] && python3 -c "import json,sys; r=json.load(open('$OUT/unet_cuda.json'))['rows']; sys.exit(0 if any(c['rel_err']<0.05 for x in r for c in x['cuda']) else 1)"; then
  echo "=== the exported DDIM-16 policy on both runtime backends (infer_latency.py) at $SECONDS s"
  timeout 240 python benchmarks/infer_latency.py --backends=xla,unet_kernels --samplers=ddim16 --sizes=96x96 \
    --dtypes=bfloat16 --quantize=${QUANTIZE:-none,int8} --throughput_batch=0 --calls=200 --commit=$SHA \
    --out=$OUT/infer_latency_kernels.json 2>&1 | grep -v "^ *$" | tail -30
fi
[ "${PROBE:-1}" = 0 ] && exit
echo "=== reduction probe at $SECONDS s"
timeout 150 python benchmarks/reduction_probe.py --shapes=256x16x256,256x8x512,64x16x512 \
  --cases=colsum,colsum_dot,block_unet1d_mish,block_dot_sums --out=$OUT/reduction_probe_dot.json 2>&1 | tail -25
echo "done at $SECONDS s"
