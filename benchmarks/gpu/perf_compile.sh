#!/bin/bash
# One device call, after perf.sh on the same warm machine: the PyTorch baseline's torch.compile training rows
# (~490 s for the three CNN configs on an H200 in session 48). CONFIGS=a,b names other baseline configs (e.g.
# pusht_keypoint_transformer,pusht_image_transformer, which have had no compiled rows yet); LIMIT=S ends the rows by
# S s (default 570), for a call given less than the full 600 s.
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
timeout ${LIMIT:-570} python benchmarks/torch_baseline/bench.py \
  --configs=${CONFIGS:-pusht_keypoint_cnn,robomimic_two_view_image_cnn,pusht_image_cnn} --modes=compile_bf16,compile \
  --infer_configs= --steps=50 --warmup=5 --out=$OUT/torch_compile.json 2>&1 | grep -v -i warp | tail -25
echo "done at $SECONDS s"
