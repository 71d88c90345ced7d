#!/bin/bash
# How long the GPU machine takes to render the carried Square demos' recorded states (make_demos --images_from,
# EGL, WORKERS processes), stopped after LIMIT_S s; the progress bar's last line gives the rate. Carry: .gl .carry_rs
# .carry_sq. Usage: [WORKERS=16] bash benchmarks/gpu/render_time.sh [LIMIT_S]
LIMIT=${1:-120}
nvidia-smi --query-gpu=name --format=csv,noheader
. benchmarks/gpu/robosuite_env.sh
echo "=== set up at $SECONDS s"
timeout $LIMIT python3 tools/make_demos.py --task=square --images_from=.carry_sq/square_lowdim.hdf5 \
  --workers=${WORKERS:-16} --out=/tmp/render_time.hdf5 > $OUT/render_time.log 2>&1
echo "rc $? at $SECONDS s"
tr '\r' '\n' < $OUT/render_time.log | grep "square images" | awk 'NR % 25 == 1' | cut -c1-90
tr '\r' '\n' < $OUT/render_time.log | grep "square images\|wrote" | tail -2 | cut -c1-120
cp /tmp/render_time.json $OUT/ 2>/dev/null; true
