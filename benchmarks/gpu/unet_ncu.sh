#!/bin/bash
# One device call (~5 min, #5): Nsight Compute on the batch-1 U-Net step's CUDA kernels, then the tile-buffer sweep.
#   1. ncu (--set full, clocks left alone) on COUNT conv_w8 launches from launch SKIP of one eager step
#      (benchmarks/unet_cuda.py --check_only, JAX on the CPU); FORMAT int8 (default) or bf16. Launch 3 is a
#      1.3 MB down0 convolution, 13 the first 21 MB (int8) 2048-channel one. Writes the report, its details page
#      and its raw metrics (CSV) under $OUT and prints the lines that say where the warps stall.
#   2. unet_cuda.py with STAGES (default 3,4,5,7) tile buffers per block, FORMAT, 264 blocks a launch.
# Carry: .whl_min. Usage: bash benchmarks/gpu/unet_ncu.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: unet_ncu.sh SHA (got SHA '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name,clocks.max.sm,clocks.max.mem --format=csv,noheader
NCU=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
FMT=${FORMAT:-int8}
echo "=== ncu ($NCU) on conv_w8 launches ${SKIP:-3}..+${COUNT:-11}, $FMT, at $SECONDS s"
JAX_PLATFORMS=cpu timeout 300 $NCU --clock-control none -k regex:conv_w8 --launch-skip ${SKIP:-3} \
  --launch-count ${COUNT:-11} --set full -f -o $OUT/unet_ncu python benchmarks/unet_cuda.py --check_only \
  --targets=264 --formats=$FMT --stages=3 --out=$OUT/unet_ncu_check.json 2>&1 | grep -v "^==PROF==" | tail -40
if [ -f $OUT/unet_ncu.ncu-rep ]; then
  $NCU -i $OUT/unet_ncu.ncu-rep --page details > $OUT/unet_ncu_details.txt 2>&1
  $NCU -i $OUT/unet_ncu.ncu-rep --page raw --csv > $OUT/unet_ncu_raw.csv 2>&1
  $NCU -i $OUT/unet_ncu.ncu-rep --page source --csv --print-source sass > $OUT/unet_ncu_source.csv 2>&1
  ls -la $OUT
  grep -E "conv_w8|Duration|DRAM Throughput|Warp Cycles Per Issued|Issue Slots Busy|No Eligible|Eligible Warps|Achieved Occupancy|Registers Per|Stall|stall" \
    $OUT/unet_ncu_details.txt | head -90
fi
echo "=== tile buffers per block, $FMT, at $SECONDS s"
timeout 200 python benchmarks/unet_cuda.py --targets=264 --formats=$FMT --stages=${STAGES:-3,4,5,7} --warps=8 \
  --xla_impls=im2col --commit=$SHA --out=$OUT/unet_cuda_stages.json 2>&1 | grep -E "XLA|CUDA," | head -20
echo "done at $SECONDS s"
