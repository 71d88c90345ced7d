#!/bin/bash
# Device calls on where the "unet_kernels" runtime call's time goes (#5). Carry .whl_min.
#   part 1 (~4 min): benchmarks/kernel_call_timeline.py, every way of handing the prelude its observations, with
#     weight packs none and all (session 44's first call, the command-buffer log and the rows without command
#     buffers, is `git show b34d454:benchmarks/gpu/kernel_call.sh`).
#   part 2 (~6 min): infer_latency.py, int8, both camera sizes, 300 calls a row, xla against unet_kernels with the
#     observations as one buffer or the fixed buffer (OBS), weight packs none and all (PACKS), merged into
#     deploy_latency.json ($OUT/deploy_latency.json replaces benchmarks/results/'s).
#   part 3 (~3 min): kernel_call_timeline.py with the kernel prelude's two ResNets one after the other and as one
#     vmapped ResNet (write_artifact(prelude_batch_views=)), the runtime's defaults (pack all, fixed_buffer).
# Usage: bash benchmarks/gpu/kernel_call.sh 1|2|3 SHA
PART=$1; SHA=$2
[[ $PART =~ ^[123]$ && $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: kernel_call.sh 1|2|3 SHA (got '$PART' '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
quiet() { grep -v "Warning\|cuda_timer\|^    @" | cut -c1-220; }
if [ "$PART" = 1 ]; then
  timeout 400 python benchmarks/kernel_call_timeline.py --inputs=numpy,fixed_buffer,device_premade,device_fresh,device_same \
    --packs=none,all --commit=$SHA --out=$OUT/kernel_call_timeline.json 2>&1 | quiet
elif [ "$PART" = 3 ]; then
  timeout 300 python benchmarks/kernel_call_timeline.py --inputs=numpy,fixed_buffer --packs=all --batch_views=0,1 \
    --commit=$SHA --out=$OUT/kernel_call_timeline_batch_views.json 2>&1 | quiet
else
  timeout 400 python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96,240x320 \
    --calls=300 --throughput_batch=0 --quantize=int8 --backends=xla,unet_kernels --obs_transfers=${OBS:-buffer,fixed_buffer} \
    --packs=${PACKS:-none,all} --commit=$SHA --out=$OUT/lat_kernels.json \
    --merge_into=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json 2>&1 | grep "p50 \|Error" | cut -c1-260
fi
echo "done at $SECONDS s"
