#!/bin/bash
# One device call (~3 min; carry .whl_min): benchmarks/fetch_latency.py, how the exported two-view call's result
# reaches the host (np.asarray, copy_to_host_async, a pinned-host output) for DDIM 1 and 16 and a tiny call.
# Usage: bash benchmarks/gpu/fetch_call.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: fetch_call.sh SHA (got '$SHA')"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
timeout ${LIMIT_S:-220} python benchmarks/fetch_latency.py --commit=$SHA --out=$OUT/fetch.json 2>&1 \
  | grep -v "Warning\|cuda_timer\|^    @" | cut -c1-220
echo "done at $SECONDS s"
