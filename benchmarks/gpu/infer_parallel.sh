#!/bin/bash
# One device call (~4 min, estimated): the exported two-view 96x96 policy at batch 1, bf16 with int8 U-Net kernels,
# DDIM 16 sequential against DDIM 16 solved by K Picard iterations (K = 4, 6, 8, 16; dp_jax.export
# --parallel_iterations=K, each iteration one denoiser call of batch 16). K = 16 is exact and tells what a batch-16
# call costs against a batch-1 one; benchmarks/results/parallel_ddim_*.json say how many iterations a trained policy
# needs. Carry: .whl_min. Writes $OUT/infer_latency_parallel.json.
# Usage: bash benchmarks/gpu/infer_parallel.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: infer_parallel.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96 --quantize=int8 \
  --parallel=0,4,6,8,16 --calls=300 --throughput_batch=0 --out=$OUT/infer_latency_parallel.json --commit=$SHA 2>&1 \
  | grep -v -i "warn" | tail -8
echo "done at $SECONDS s"
