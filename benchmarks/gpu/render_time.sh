#!/bin/bash
# How long the GPU machine takes to render the carried Square demos' recorded states (make_demos --images_from,
# EGL, WORKERS processes), stopped after LIMIT_S s; the progress bar's last line gives the rate. Carry: .gl .carry_rs
# .carry_sq. Usage: [WORKERS=16] bash benchmarks/gpu/render_time.sh [LIMIT_S]
LIMIT=${1:-120}; ROOT=$PWD
nvidia-smi --query-gpu=name --format=csv,noheader
for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig
V=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json; [ -f $V ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$V
[ -d /tmp/rs/robosuite ] || { mkdir -p /tmp/rs && python3 -m zipfile -e .carry_rs/robosuite_py312.zip /tmp/rs; }
export DP_JAX_ROBOSUITE_PYTHON=$ROOT/.carry_rs/rspython MUJOCO_GL=egl PYTHONPATH=$ROOT
echo "=== set up at $SECONDS s"
timeout $LIMIT python3 tools/make_demos.py --task=square --images_from=.carry_sq/square_lowdim.hdf5 \
  --workers=${WORKERS:-16} --out=/tmp/render_time.hdf5 > $OUT/render_time.log 2>&1
echo "rc $? at $SECONDS s"
tr '\r' '\n' < $OUT/render_time.log | grep "square images" | awk 'NR % 25 == 1' | cut -c1-90
tr '\r' '\n' < $OUT/render_time.log | grep "square images\|wrote" | tail -2 | cut -c1-120
cp /tmp/render_time.json $OUT/ 2>/dev/null; true
