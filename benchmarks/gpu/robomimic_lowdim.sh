#!/bin/bash
# One device call (~9 min): Square and Lift low-dim from 200 scripted demos each, trained (bf16) and evaluated once,
# at the end, in robosuite with 16 workers (Square: ~2.5 min for 20k steps, ~2.5 min to evaluate; Lift 14k steps and
# its evaluation: ~4 min on an H100). TASKS="lift" (or "square") runs one. Each run's whole log is in $OUT.
# Carry: .gl .whl_min .carry_rs .carry/{square,lift}_lowdim_200_f32.{hdf5,json} (36 MB; see benchmarks/GPU.md;
# .gl holds the libEGL/libglvnd debs the image lacks).
# Usage: bash benchmarks/gpu/robomimic_lowdim.sh SHA [END_S] [SQUARE_STEPS] [LIFT_STEPS]
SHA=$1; END=${2:-540}; SQ=${3:-20000}; LIFT=${4:-10000}; ROOT=$PWD
[[ $SHA =~ ^[0-9a-f]{7,40}$ && $END =~ ^[0-9]+$ && $SQ =~ ^[0-9]+$ && $LIFT =~ ^[0-9]+$ ]] \
  || { echo "usage: robomimic_lowdim.sh SHA [END_S] [SQUARE_STEPS] [LIFT_STEPS] (got: $*)"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$ROOT PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
. benchmarks/gpu/robosuite_env.sh
export DP_JAX_PROGRESS=1  # episode bar in the log
run() {  # config-file variant steps timeout_s; the whole log (tqdm bars with their elapsed times) is $OUT/<task>.log
  [ $4 -ge 60 ] || { echo "=== $1 skipped: $4 s left before END_S"; return; }  # (timeout 0 would mean no limit)
  echo "=== $1 at $SECONDS s, $3 steps, $4 s at most"
  timeout $4 python benchmarks/robomimic_score.py --config=configs/$1.py:$2 \
    --config.dataset.path=.carry/${1}_lowdim_200_f32.hdf5 --config.train.num_steps=$3 \
    --config.eval.every_steps=0 --config.train.checkpoint_every=$3 \
    --config.policy.compute_dtype=bfloat16 --config.eval.robosuite.n_workers=16 \
    --workdir=/tmp/$1 --result=$OUT/${1}_lowdim_cnn.json --commit=$SHA > $OUT/$1.log 2>&1
  tr '\r' '\n' < $OUT/$1.log | grep -v -i warn | grep -v "^$" | grep -v "^robosuite:\|^train:" | tail -6
  for bar in train robosuite; do tr '\r' '\n' < $OUT/$1.log | grep "^$bar:" | tail -1; done
}
[ -n "$TASKS" ] || TASKS="square lift"  # TASKS=lift: Lift only
for t in $TASKS; do
  case $t in
    square) run square lowdim $SQ $((END - SECONDS)) ;;  # dp_jax.train checks the robosuite worker first,
    lift) run lift robomimic_lowdim $LIFT $((END - SECONDS)) ;;  # so a broken setup fails in seconds
  esac
done
echo "done at $SECONDS s"
