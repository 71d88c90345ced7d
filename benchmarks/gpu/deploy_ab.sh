#!/bin/bash
# One device call (~9 min) for #5: session 44's two untimed changes, then its figures with whichever win, all rows
# of step 2 in one process. Carry .whl_min.
#   1. benchmarks/unet_cuda.py (~2 min): the int8 step on the kernels with each residual 1x1 convolution in a
#      launch of its own and in its block's first launch (merge_residuals 0,1), each checked against the NumPy plan.
#   2. benchmarks/infer_latency.py (~7 min): the exported int8 two-view DDIM-16 policy at 96x96 and 240x320, 300
#      calls a row: the xla backend (pack all, one observation buffer) and the unet_kernels backend (pack all,
#      fixed_buffer) with the kernel prelude's ResNets one after the other and as one (prelude_batch_views 0,1)
#      and merge_residuals 0,1 (0 alone where step 1 found the merged step wrong). The fastest rows are merged
#      into deploy_latency.json ($OUT/deploy_latency.json replaces benchmarks/results/'s).
# Usage: bash benchmarks/gpu/deploy_ab.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: deploy_ab.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
quiet() { grep -v "Warning\|cuda_timer\|^    @\|^ *$" | cut -c1-260; }
timeout 150 python benchmarks/unet_cuda.py --targets=264 --formats=int8 --merge_residuals=0,1 --xla_impls=im2col \
  --commit=$SHA --out=$OUT/unet_cuda_merge.json 2>&1 | quiet | grep -v "^  "
MERGES=$(python3 -c "
import json
rows = [c for r in json.load(open('$OUT/unet_cuda_merge.json'))['rows'] for c in r['cuda']]
right = [c['merge_residuals'] for c in rows if c['rel_err'] < 0.05 and c.get('pdl_rel_err', 1) < 0.05]
print(','.join(str(int(m)) for m in (False, True) if m in right))" 2>/dev/null)
echo "=== merge_residuals settings right on this card: '${MERGES:-none}' at $SECONDS s"
[ -n "$MERGES" ] || exit 1
timeout 420 python benchmarks/infer_latency.py --samplers=ddim16 --dtypes=bfloat16 --sizes=96x96,240x320 --calls=300 \
  --throughput_batch=0 --quantize=int8 --backends=xla,unet_kernels --packs=all --obs_transfers=buffer \
  --kernel_obs_transfers=fixed_buffer --prelude_batch_views=0,1 --merge_residuals=$MERGES --commit=$SHA \
  --out=$OUT/infer_latency_deploy_ab.json --merge_into=benchmarks/results/deploy_latency.json:$OUT/deploy_latency.json \
  2>&1 | grep "p50 \|Error" | cut -c1-300
echo "done at $SECONDS s"
