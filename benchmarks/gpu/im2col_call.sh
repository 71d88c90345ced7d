#!/bin/bash
# Two device calls on the exported two-view call with im2col ResNets (session 40's change; GPU.md, next runs, item 0).
# Carry: .whl_min. Send part 2 at once after part 1 (the machine goes back 30 s after a call).
#   part 1 (~5 min): call_timeline.py for DDIM 1 and 16, DDIM 1 again with --obs_transfer=pinned_buffer, and the
#     DDIM-16 row under command buffers for loops (WHILE, CONDITIONAL; session 40's 70 s printed nothing, so 200 s).
#   part 2 (~6 min): infer_latency.py, DDIM 16, unroll 1 and 16 x none and int8 x im2col and shift_add U-Net convs x
#     the observations as arrays or one buffer, in one process; its JSON is the row set to commit.
#   part 3 (~3 min): part 2's fastest setting (UNROLL, QUANTIZE, CONV, OBS; HOST: pinned and/or device output;
#     BACKENDS: xla and/or unet_kernels) at
#     both camera sizes, 300 calls, merged into deploy_latency.json (#5's figures; $OUT/deploy_latency.json replaces
#     benchmarks/results/'s).
# Usage: [UNROLL=1 QUANTIZE=int8 CONV=im2col OBS=buffer HOST=pinned BACKENDS=xla] bash benchmarks/gpu/im2col_call.sh 1|2|3 SHA
PART=$1; SHA=$2
[[ $PART =~ ^[123]$ && $SHA =~ ^[0-9a-f]{7,40}$ ]] \
  || { echo "usage: im2col_call.sh 1|2|3 SHA (got '$PART' '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
quiet() { grep -v "Warning\|cuda_timer\|^    @" | cut -c1-220; }
LAT="--samplers=ddim16 --dtypes=bfloat16 --sizes=96x96 --calls=200 --throughput_batch=0 --quantize=none --commit=$SHA"
if [ "$PART" = 1 ]; then
  timeout 150 python benchmarks/call_timeline.py --top=30 --commit=$SHA --out=$OUT/timeline.json 2>&1 | quiet
  timeout 100 python benchmarks/call_timeline.py --samplers=ddim1 --obs_transfer=pinned_buffer --top=30 --commit=$SHA \
    --out=$OUT/timeline_pinned_buffer.json 2>&1 | quiet
  XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL timeout 200 \
    python benchmarks/infer_latency.py $LAT --out=$OUT/lat_cmdbuf_loops.json 2>&1 | grep "p50 \|Error" | cut -c1-220
elif [ "$PART" = 2 ]; then
  timeout 560 python benchmarks/infer_latency.py $LAT --unrolls=1,16 --quantize=none,int8 \
    --conv_impls=im2col,shift_add --obs_transfers=arrays,buffer --out=$OUT/lat_grid.json 2>&1 | grep "p50 \|Error" | cut -c1-220
else
  timeout 560 python benchmarks/infer_latency.py ${LAT/--calls=200/--calls=300} --sizes=96x96,240x320 \
    --unrolls=${UNROLL:-1} --quantize=${QUANTIZE:-int8} --conv_impls=${CONV:-im2col} --obs_transfers=${OBS:-buffer} --host_outputs=${HOST:-pinned} \
    --backends=${BACKENDS:-xla} \
    --out=$OUT/lat_sizes.json --merge_into=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json 2>&1 \
    | grep "p50 \|Error" | cut -c1-220
fi
echo "done at $SECONDS s"
