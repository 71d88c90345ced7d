#!/bin/bash
# Device calls on where the "unet_kernels" runtime call's time goes (#5). Carry .whl_min.
#   part 1 (~4 min): benchmarks/kernel_call_timeline.py (host phases and sampler-stream events, the prelude's
#     observations as a numpy buffer, a fresh device buffer, or the same device buffer every call); the same with
#     XLA's command-buffer log (TF_CPP_VMODULE=command_buffer_thunk=3, 3 calls a phase: is the prelude's command
#     buffer re-recorded every call?); the numpy and same-buffer rows again with XLA's command buffers off.
#   part 2 (~8 min): the timeline with the runtime's obs_transfer "fixed_buffer" beside numpy and the same device
#     buffer; then infer_latency.py, int8, both camera sizes, 300 calls a row, xla against unet_kernels with the
#     observations as one buffer or the fixed buffer, weight packs none and all, merged into deploy_latency.json
#     ($OUT/deploy_latency.json replaces benchmarks/results/'s).
# Usage: bash benchmarks/gpu/kernel_call.sh 1|2 SHA
PART=$1; SHA=$2
[[ $PART =~ ^[12]$ && $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: kernel_call.sh 1|2 SHA (got '$PART' '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
quiet() { grep -v "Warning\|cuda_timer\|^    @" | cut -c1-220; }
if [ "$PART" = 1 ]; then
  timeout 200 python benchmarks/kernel_call_timeline.py --inputs=numpy,device_fresh,device_same --commit=$SHA \
    --out=$OUT/kernel_call_timeline.json 2>&1 | quiet
  echo "=== command-buffer log at $SECONDS s"
  TF_CPP_VMODULE=command_buffer_thunk=3 TF_CPP_MIN_LOG_LEVEL=0 timeout 150 python benchmarks/kernel_call_timeline.py \
    --calls=3 --inputs=numpy,device_same 2>&1 | grep -i "command buffer\|^tiny\|^numpy\|^device" \
    | sed 's/^.*command_buffer_thunk.cc:[0-9]*\] //' | cut -c1-200 | head -120
  echo "=== without command buffers at $SECONDS s"
  XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 150 python benchmarks/kernel_call_timeline.py \
    --inputs=numpy,device_same --commit=$SHA --out=$OUT/kernel_call_timeline_no_cmdbuf.json 2>&1 | quiet
else
  timeout 150 python benchmarks/kernel_call_timeline.py --inputs=numpy,fixed_buffer,device_same --commit=$SHA \
    --out=$OUT/kernel_call_timeline.json 2>&1 | quiet
  echo "=== infer_latency at $SECONDS s"
  timeout 400 python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96,240x320 \
    --calls=300 --throughput_batch=0 --quantize=int8 --backends=xla,unet_kernels --obs_transfers=buffer,fixed_buffer \
    --packs=none,all --commit=$SHA --out=$OUT/lat_kernels.json \
    --merge_into=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json 2>&1 | grep "p50 \|Error" | cut -c1-260
fi
echo "done at $SECONDS s"
