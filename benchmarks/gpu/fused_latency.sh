#!/bin/bash
# One device call (~4 min): batch-1 latency of the exported two-view image policy (DDIM 16, bf16, 96x96 and 240x320
# views) with XLA's U-Net and with the Triton one (dp_jax.models.unet1d_pallas, --fused), same call, same card; the
# Triton rows carry the largest difference of their actions from the XLA rows'. The best DDIM-16 figures are merged
# into a copy of deploy_latency.json under $OUT. Carry: .whl_min. LIMIT=S caps the benchmark (default 280 s).
# Usage: bash benchmarks/gpu/fused_latency.sh SHA
SHA=$1; ROOT=$PWD
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: fused_latency.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$ROOT PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
timeout ${LIMIT:-280} python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96,240x320 \
  --fused=0,1 --throughput_batch=0 --calls=200 --commit=$SHA --out=$OUT/infer_latency_fused.json \
  --merge_into=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json 2>&1 | grep -v -i warn | tail -14
echo "fused_latency done at $SECONDS s"
