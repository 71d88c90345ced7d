#!/bin/bash
# One device call (~3 min): the exported two-view policy at batch 1, bf16 DDIM 16, with its kernels in the compute
# dtype against int8 U-Net kernels (dp_jax.export --quantize=int8), at both camera sizes, each row traced; the
# fastest 96x96 and 240x320 figures also go into a copy of deploy_latency.json. Carry: .whl_min.
# SIZES=96x96 measures the two-view 96x96 policy of the 5 ms target only (estimated ~2 min with the start, for a
# budget of ~300-450 s) and writes no deploy_latency.json copy, whose 240x320 figures would then keep another run's
# device and commit.
# Usage: [SIZES=96x96] bash benchmarks/gpu/infer_int8.sh SHA
SHA=$1; SIZES=${SIZES:-96x96,240x320}; MERGE=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json
[[ $SHA =~ ^[0-9a-f]{7,40}$ && $SIZES =~ ^[0-9]+x[0-9]+(,[0-9]+x[0-9]+)*$ ]] \
  || { echo "usage: [SIZES=96x96] infer_int8.sh SHA (got '$SHA', SIZES=$SIZES)"; exit 2; }
[ "$SIZES" = 96x96,240x320 ] || MERGE=
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=$SIZES --quantize=none,int8 \
  --trace --calls=300 --throughput_batch=0 --out=$OUT/infer_latency_int8.json --commit=$SHA \
  ${MERGE:+--merge_into=$MERGE} 2>&1 \
  | grep -v -i "warn\|^ *[0-9.]* ms x" | tail -24
echo "done at $SECONDS s"
