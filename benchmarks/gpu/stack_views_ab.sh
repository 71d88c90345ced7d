#!/bin/bash
# One device call (~5 min): config.policy.stack_views (the two views' ResNets as one vmapped module) against one
# ResNet call per view, on one card in one call: the two-view bf16 training step (train_ab.sh, a row each) and the
# exported two-view 96x96 policy at batch 1, DDIM 16, int8 U-Net kernels (infer_latency.py, both settings).
# Counted without a device (results/gpu_kernel_counts_stack_views_h100.json): 1251 -> 943 kernels per training step,
# 385 -> 272 per policy call. Carry: .whl_min. Writes $OUT/train_default.json, $OUT/train_set_stacked.json and
# $OUT/infer_latency_stack_views.json.
# Usage: bash benchmarks/gpu/stack_views_ab.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: stack_views_ab.sh SHA (got '$SHA')"; exit 2; }
WHL=.whl_min VARIANTS=two_view OVERRIDES="stacked:policy.stack_views=true" bash benchmarks/gpu/train_ab.sh $SHA || exit
PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 timeout $((590 - SECONDS)) python benchmarks/infer_latency.py \
  --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96 --quantize=int8 --stack_views=false,true --calls=300 \
  --throughput_batch=0 --out=$OUT/infer_latency_stack_views.json --commit=$SHA 2>&1 | grep "p50\|Error"
echo "done at $SECONDS s"
