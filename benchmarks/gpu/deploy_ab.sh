#!/bin/bash
# Device calls for #5: sessions 44 and 45's untimed changes, then its figures with whichever win, every row of a
# call's step 2 in one process. Carry .whl_min.
#   1. (skipped where MERGES is given) benchmarks/unet_cuda.py (~2 min): the int8 step on the kernels with each
#      residual 1x1 convolution in a launch of its own and in its block's first launch (merge_residuals 0,1), each
#      checked against the NumPy plan, with and without PDL.
#   2. benchmarks/infer_latency.py (~4 min a camera size): the exported int8 two-view DDIM-16 policy, 300 calls a
#      row: the xla backend (pack all, one observation buffer) and the unet_kernels backend (pack all,
#      fixed_buffer) with the kernel prelude's ResNets one after the other and as one on prepared weights
#      (prelude_batch_views 0,1) x merge_residuals in MERGES (step 1's: 0,1, or 0 alone where the merged step was
#      wrong). The fastest rows are merged into deploy_latency.json ($OUT/deploy_latency.json replaces
#      benchmarks/results/'s before the next call).
# Usage: bash benchmarks/gpu/deploy_ab.sh SHA                         (96x96, with step 1)
#        SIZES=240x320 MERGES=0,1 bash benchmarks/gpu/deploy_ab.sh SHA   (the second size, step 1's MERGES)
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: deploy_ab.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
quiet() { grep -v "Warning\|cuda_timer\|^    @\|^ *$\|^  " | cut -c1-260; }
if [ -z "$MERGES" ]; then
  timeout 170 python benchmarks/unet_cuda.py --targets=264 --formats=int8 --merge_residuals=0,1 --xla_impls=im2col \
    --commit=$SHA --out=$OUT/unet_cuda_merge.json 2>&1 | quiet
  MERGES=$(python3 -c "
import json
rows = [c for r in json.load(open('$OUT/unet_cuda_merge.json'))['rows'] for c in r['cuda']]
right = [c['merge_residuals'] for c in rows if c['rel_err'] < 0.05 and c.get('pdl_rel_err', 1) < 0.05]
print(','.join(str(int(m)) for m in (False, True) if m in right) or 0)" 2>/dev/null || echo 0)
fi
echo "=== merge_residuals settings timed: $MERGES (at $SECONDS s)"
timeout 400 python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=${SIZES:-96x96} --calls=300 \
  --throughput_batch=0 --quantize=int8 --backends=xla,unet_kernels --packs=all --obs_transfers=buffer \
  --kernel_obs_transfers=fixed_buffer --prelude_batch_views=0,1 --merge_residuals=$MERGES --commit=$SHA \
  --out=$OUT/infer_latency_deploy_ab.json --merge_into=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json \
  2>&1 | grep "p50 \|Error" | cut -c1-300
echo "done at $SECONDS s"
