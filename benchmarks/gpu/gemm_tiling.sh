#!/bin/bash
# One device call (~1-2 min): the tiling XLA's autotuner gives the batch-1 U-Net GEMMs of the exported two-view bf16
# DDIM-16 call (#5: its 42 MB GEMMs stream at 3.6 TB/s, unet_kernels' at 2.15). One short infer_latency row with
# the optimized HLO dumped; $OUT/gemm_tiling.txt keeps each Triton GEMM fusion's line: its shapes and its
# block_level_fusion_config (output tile, warps, stages, TMA). Without a device XLA picks 8 x 16 output tiles,
# 2 warps and 1 stage for the 42 MB GEMM (NOTES.md, session 37); this shows what the card's autotuning picks.
# Carry: .whl_min. Usage: bash benchmarks/gpu/gemm_tiling.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: gemm_tiling.sh SHA (got SHA '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
XLA_FLAGS=--xla_dump_to=/tmp/dump timeout 240 python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 \
  --sizes=96x96 --calls=20 --throughput_batch=0 --commit=$SHA --out=$OUT/lat_dump.json > /tmp/lat_dump.log 2>&1
grep "p50" /tmp/lat_dump.log | tail -2
grep -h "gemm_fusion_dot[._0-9]* = .*block_level_fusion_config" /tmp/dump/*gpu_after_optimizations.txt \
  | sed -E 's/, metadata=\{[^}]*\}//' | sort -u > $OUT/gemm_tiling.txt
echo "$(wc -l < $OUT/gemm_tiling.txt) GEMM fusions; the 42 MB ones (f32[16,4,2048] with K split 16 ways):"
grep "f32\[16,4,2048\]" $OUT/gemm_tiling.txt | grep -o '"block_level_fusion_config":{[^}]*}[^}]*}' | sort | uniq -c
echo "done at $SECONDS s"
