#!/bin/bash
# One device call (~6 min): the U-Net's convolutions as im2col GEMMs (the default) against shift_add
# (config.policy.unet.conv_impl, dp_jax/models/unet1d.py correlate1d), on one card in one call: the exported two-view
# 96x96 DDIM-16 policy at batch 1 with int8 and with bf16 U-Net kernels (infer_latency.py, both impls), then the
# two-view bf16 training step (train_ab.sh, a row each). Counted without a device (benchmarks/NOTES.md, session 25):
# one batch-1 denoising step 131 -> 108 kernels (bf16), 131 -> 114 (int8). Carry: .whl_min. Writes
# $OUT/infer_latency_conv_impl.json, $OUT/train_default.json and $OUT/train_set_shift_add.json.
# Usage: bash benchmarks/gpu/conv_impl_ab.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: conv_impl_ab.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl || exit
PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 timeout 300 python benchmarks/infer_latency.py \
  --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96 --quantize=int8,none --conv_impls=im2col,shift_add --calls=300 \
  --throughput_batch=0 --out=$OUT/infer_latency_conv_impl.json --commit=$SHA 2>&1 | grep "p50\|Error"
echo "=== inference done at $SECONDS s"
WHL=.whl_min VARIANTS=two_view OVERRIDES="shift_add:policy.unet.conv_impl=shift_add" \
  bash benchmarks/gpu/train_ab.sh $SHA
echo "done at $SECONDS s"
