#!/bin/bash
# ~110 s: renders the 200 Square image demos as square_image.sh does (16 worker processes, EGL), then looks for
# corrupted frames in them (tools/check_images.py: uninitialized-buffer noise, which robosuite_render_check.py found
# in envs made by 16 processes at the same instant on this machine, session 28). Carry: .gl .whl_min .carry_rs .carry_sq.
# Writes $OUT/demo_images_check.json and $OUT/square_image_demos.json.
# Usage: [WORKERS=16] bash benchmarks/gpu/demo_images_check.sh
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
. benchmarks/gpu/robosuite_env.sh
nvidia-smi --query-gpu=name --format=csv,noheader
python tools/make_demos.py --task=square --workers=${WORKERS:-16} --compression=none \
  --out=/tmp/sqimg/demos.hdf5 --images_from=.carry_sq/square_lowdim.hdf5 2>&1 | tr '\r' '\n' | grep -v "^\[robosuite" | tail -2
cp /tmp/sqimg/demos.json $OUT/square_image_demos.json
echo "=== demos done at $SECONDS s"
python tools/check_images.py /tmp/sqimg/demos.hdf5 --out=$OUT/demo_images_check.json; echo "done at $SECONDS s (check exit $?)"
