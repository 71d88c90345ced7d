#!/bin/bash
# One device call (~4 min; carry .whl_min): where the "unet_kernels" runtime call's time goes (#5).
#   1. benchmarks/kernel_call_timeline.py: host phases and sampler-stream events, the prelude's observations as a
#      numpy buffer (the runtime's way), a fresh device buffer, or the same device buffer every call;
#   2. the same with XLA's command-buffer log (TF_CPP_VMODULE=command_buffer_thunk=3), 3 calls a phase: whether the
#      prelude's command buffer is re-recorded every call, for how many commands and how long;
#   3. the numpy row again with XLA's command buffers off.
# Usage: bash benchmarks/gpu/kernel_call.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: kernel_call.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
quiet() { grep -v "Warning\|cuda_timer\|^    @" | cut -c1-220; }
timeout 200 python benchmarks/kernel_call_timeline.py --commit=$SHA --out=$OUT/kernel_call_timeline.json 2>&1 | quiet
echo "=== command-buffer log at $SECONDS s"
TF_CPP_VMODULE=command_buffer_thunk=3 TF_CPP_MIN_LOG_LEVEL=0 timeout 150 python benchmarks/kernel_call_timeline.py \
  --calls=3 --inputs=numpy,device_same 2>&1 | grep -i "command buffer\|^tiny\|^numpy\|^device" \
  | sed 's/^.*command_buffer_thunk.cc:[0-9]*\] //' | cut -c1-200 | head -120
echo "=== without command buffers at $SECONDS s"
XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 150 python benchmarks/kernel_call_timeline.py --inputs=numpy,device_same \
  --commit=$SHA --out=$OUT/kernel_call_timeline_no_cmdbuf.json 2>&1 | quiet
echo "done at $SECONDS s"
