#!/bin/bash
# One device call (~9 min): Lift and Square low-dim from 200 scripted demos each, trained (bf16) and evaluated once,
# at the end, in robosuite with 16 workers; each run's whole log (seconds since start, episode bar) is in $OUT.
# Carry: .gl .whl_min .carry_rs .carry/{square,lift}_lowdim_200_f32.{hdf5,json} (36 MB; see benchmarks/GPU.md;
# .gl holds the libEGL/libglvnd debs the image lacks).
# Usage: bash benchmarks/gpu/robomimic_lowdim.sh SHA [END_S] [SQUARE_STEPS] [LIFT_STEPS]
SHA=$1; END=${2:-520}; SQ=${3:-20000}; LIFT=${4:-10000}; ROOT=$PWD
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$ROOT PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig
V=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json; [ -f $V ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$V
mkdir -p /tmp/rs && python3 -m zipfile -e .carry_rs/robosuite_py312.zip /tmp/rs || exit
export DP_JAX_ROBOSUITE_PYTHON=$ROOT/.carry_rs/rspython MUJOCO_GL=egl DP_JAX_PROGRESS=1  # episode bar in the log
run() {  # config-file variant steps timeout_s; the whole log goes to $OUT/<task>.log
  echo "=== $1 at $SECONDS s"
  timeout $4 python benchmarks/robomimic_score.py --config=configs/$1.py:$2 \
    --config.dataset.path=.carry/${1}_lowdim_200_f32.hdf5 --config.train.num_steps=$3 \
    --config.eval.every_steps=0 --config.train.checkpoint_every=$3 \
    --config.policy.compute_dtype=bfloat16 --config.eval.robosuite.n_workers=16 \
    --workdir=/tmp/$1 --result=$OUT/${1}_lowdim_cnn.json --commit=$SHA 2>&1 | tr '\r' '\n' \
    | grep -v -i warn | while IFS= read -r l; do echo "$SECONDS s $l"; done > $OUT/$1.log
  grep -v "robosuite:" $OUT/$1.log | tail -8; grep "robosuite:" $OUT/$1.log | awk 'NR % 10 == 1' | tail -6
}
run lift robomimic_lowdim $LIFT $((END / 2))  # dp_jax.train checks the robosuite worker first: a broken setup fails
run square lowdim $SQ $((END - SECONDS))     # in seconds; the only evaluation is at the end (50 test inits)
echo "done at $SECONDS s"
