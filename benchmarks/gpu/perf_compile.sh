#!/bin/bash
# One device call, after perf.sh on the same warm machine: the PyTorch baseline's torch.compile training rows.
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
timeout 570 python benchmarks/torch_baseline/bench.py \
  --configs=pusht_keypoint_cnn,robomimic_two_view_image_cnn,pusht_image_cnn --modes=compile_bf16,compile \
  --infer_configs= --steps=50 --warmup=5 --out=$OUT/torch_compile.json 2>&1 | grep -v -i warp | tail -25
echo "done at $SECONDS s"
