#!/bin/bash
# One device call (~1 min a row): the exported two-view latency (bf16 DDIM 16 at 96x96, unroll 1; QUANTIZE=int8,
# the default, with int8 U-Net kernels as #5 times it, or none; NORMS=flax,dot_sums times the U-Net norms side by
# side) with a kernel trace, under each XLA flag set below, then from each patched tree .ab/<name>/ there is
# (default flags). The trace gives device ms and kernels per call, and its top kernels beside their HLO shapes,
# bytes and achieved bandwidth (the row's top_kernels).
# Carry: .whl_min (.ab too if present; GPU.md says how to make a tree there). At most 8 files come back.
# CONVS=im2col,shift_add times the U-Net convolution impls side by side; AB=0 skips the .ab trees; SAMPLERS=ddim16,ddim1
# also times a one-step call, so (ddim16 - ddim1) / 15 is a denoising step and the rest the prelude (encoders, FiLMs);
# PACK=none,vectors,all times the runtime's weight packings (ExportedPolicy(pack=): fewer arguments a call).
# ROW_S: seconds a row may take (150; one row runs every sampler, conv impl and pack setting in one process).
# Usage: [QUANTIZE=int8|none] [CONVS=...] [AB=0] [SAMPLERS=...] [PACK=...] [ROW_S=...] bash benchmarks/gpu/latency_trace.sh SHA [NAME ...]   (NAMEs: flag sets; default: default)
SHA=$1; shift
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: latency_trace.sh SHA [NAME ...] (got SHA '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
source benchmarks/gpu/xla_flags.sh  # CMDBUF
declare -A SETS=(  # name -> XLA_FLAGS. The fusion flags that merge reductions with their neighbours were checked by
  # deviceless compilation instead (benchmarks/gpu_kernel_count.py, NOTES.md session 8): none cuts the kernel count.
  [default]=""
  [cmdbuf_unrolled]="$CMDBUF --xla_gpu_command_buffer_unroll_loops=true"
  # Programmatic dependent launch: a kernel may start while the one before it finishes (our CUDA kernels took back
  # ~45 of ~55 us of launch dependencies a step with it, NOTES.md session 35). On XLA's kernels a tie (session 39).
  [pdl]="--xla_gpu_enable_pdl=true"
  # Command buffers that remap their buffers (VMM) instead of updating every command when a call's arguments
  # move (updating may be why session 37's command buffers gained nothing).
  [cmdbuf_va]="$CMDBUF --xla_gpu_command_buffer_update_mode=NEVER_UPDATE"
  [nocmdbuf]="--xla_gpu_enable_command_buffer="
  [pdl_nocmdbuf]="--xla_gpu_enable_pdl=true --xla_gpu_enable_command_buffer="
)
NAMES=${*:-default}
A="--samplers=${SAMPLERS:-ddim16} --dtypes=bfloat16 --calls=200 --throughput_batch=0 --sizes=96x96 --unrolls=1 --trace --commit=$SHA"
A="$A --quantize=${QUANTIZE:-int8} --norm_impls=${NORMS:-dot_sums} --conv_impls=${CONVS:-im2col}"
A="$A${PACK:+ --packs=$PACK}"  # only when set: older .ab trees lack the flag
row() {  # name script flags: one timed run; its kernels, top 5 kernels and p50 printed, its JSON in $OUT
  echo "=== $1 at $SECONDS s, XLA_FLAGS=$3"
  XLA_FLAGS=$3 timeout ${ROW_S:-150} python $2 $A --out=$OUT/lat_$1.json > /tmp/lat_$1.log 2>&1
  grep "kernels:\|by kind\|Error\|nknown" /tmp/lat_$1.log | tail -3; grep "us x" /tmp/lat_$1.log | head -8
  grep "unroll .*p50" /tmp/lat_$1.log
}
for name in $NAMES; do
  [ -n "${SETS[$name]+set}" ] || { echo "no flag set '$name' (known: ${!SETS[*]})"; continue; }
  row $name benchmarks/infer_latency.py "${SETS[$name]}"
done
[ "${AB:-1}" = 0 ] || for tree in .ab/*/; do  # A/B: the same run from each patched copy of the tree
  [ -f $tree/benchmarks/infer_latency.py ] && row ab_$(basename $tree) $tree/benchmarks/infer_latency.py ""
done
echo "done at $SECONDS s"
