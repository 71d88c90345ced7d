#!/bin/bash
# Square image (two 84x84 views) end to end on the GPU machine: 200 scripted demos rendered there (EGL, 16 worker
# processes, one BLAS thread each), trained (bf16) and evaluated once, at the end, in robosuite; the run's whole log is
# $OUT/square_image.log, whose progress bars carry the training and validation (EMA) losses every 500 steps. No
# video: the GPU image lacks imageio-ffmpeg (~30 MB more to carry); the result's failed_stage_max_mean says where the
# failed episodes stopped. Carry: .gl .whl_min .carry_rs .carry_sq (63 MB; .gl: the libEGL debs; .carry_sq: the demos
# simulated without images on the development machine, so that only their rendering runs here; without it the demos
# are simulated and rendered here, 201 s in session 16). The demos are written uncompressed (1.9 GB in /tmp): on the
# development CPU that saved ~20 s of gzip writing and up to ~40 s of reading (benchmarks/NOTES.md, session 17).
# With LIMIT_S > 0 training checkpoints and stops after LIMIT_S s (at most until the call's 555 s mark); the same
# command issued within the machine's idle window resumes it (/tmp survives while the machine is warm). The final
# evaluation (~230 s with 16 workers: 175 s of episodes in session 24, plus starting the workers and compiling) starts
# only if it can end inside the call; otherwise the next call evaluates only. Session 24 lost a 70k-step result when
# the timeout struck as its evaluation ended.
# BATCH=N trains at batch N instead of the config's 64 (the paper's): at 128 the two-view step is modeled 1.7x the
# samples per second (benchmarks/NOTES.md, session 14), so half the steps see as many epochs in ~60% of the time.
# EXTRA="--config.key=value ..." adds config overrides, e.g. the object state as a diagnostic input:
# EXTRA="--config.policy.lowdim_keys=('object','robot0_eef_pos','robot0_eef_quat','robot0_gripper_qpos')".
# The evaluation's results count the camera frames rendered again and any that reached the policy as noise
# (rerendered_frames, noisy_frames: envs/robosuite_eval.py).
# Usage: [INT8=1] [EARLIER=1] [BATCH=N] [EXTRA=...] [RENDER_CHECK=1] bash benchmarks/gpu/square_image.sh SHA [STEPS] [LIMIT_S]
SHA=$1; STEPS=${2:-30000}; LIMIT=${3:-0}; ROOT=$PWD
[[ $SHA =~ ^[0-9a-f]{7,40}$ && $STEPS =~ ^[0-9]+$ && $LIMIT =~ ^[0-9]+$ && ( -z $BATCH || $BATCH =~ ^[1-9][0-9]*$ ) ]] \
  || { echo "usage: [INT8=1] [BATCH=N] square_image.sh SHA [STEPS] [LIMIT_S] (got: $*, BATCH=$BATCH)"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$ROOT PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
. benchmarks/gpu/robosuite_env.sh
export DP_JAX_PROGRESS=1  # bars in the log
# Once per machine, first (~25 s): 16 robosuite envs made at once, their frames measured
# (benchmarks/robosuite_eval_image_check.py). In session 28 such envs rendered noise in each freshly started machine's
# first call; the workers render noise frames again and the evaluation runs a noisy episode again, and this says
# whether that cures it (noisy_frames 0 after noise_reruns).
[ -f /tmp/sqimg/eval_image_check.json ] || { mkdir -p /tmp/sqimg; timeout 90 python benchmarks/robosuite_eval_image_check.py \
  --episodes=16 --steps=24 --out=/tmp/sqimg/eval_image_check.json 2>&1 | grep "noise frames"; }
cp /tmp/sqimg/eval_image_check.json $OUT/ 2>/dev/null
demos() { python tools/make_demos.py --task=square --workers=16 --compression=none --out=/tmp/sqimg/demos.hdf5 "$@" 2>&1 \
  | tr '\r' '\n' | grep -v "^\[robosuite" | tail -3; }
[ -f /tmp/sqimg/demos.hdf5 ] || [ ! -f .carry_sq/square_lowdim.hdf5 ] || demos --images_from=.carry_sq/square_lowdim.hdf5
[ -f /tmp/sqimg/demos.hdf5 ] || demos --n=200 --images --seed=1000  # no carried demos, or rendering them failed
cp /tmp/sqimg/demos.json $OUT/square_image_demos.json
grep '"noisy_frames"' /tmp/sqimg/demos.json  # noise frames left in the demos (make_demos checks them; 0 expected)
echo "=== demos done at $SECONDS s"
# RENDER_CHECK=1, once per machine (~40 s): do camera images depend on how the env started? (render_check.sh)
[ "${RENDER_CHECK:-0}" = 1 ] && { [ -f /tmp/sqimg/render_check.json ] \
  || bash benchmarks/gpu/render_check.sh /tmp/sqimg/render_check.json; cp /tmp/sqimg/render_check*.* $OUT/; }
# Training must checkpoint (~15 s for 4 GB) before the call's 590 s timeout, however long the demos took.
[ $LIMIT -gt 0 ] && LIMIT=$(( LIMIT < 555 - SECONDS ? LIMIT : 555 - SECONDS ))
timeout $((590 - SECONDS)) python benchmarks/robomimic_score.py --config=configs/square.py:image \
  --config.dataset.path=/tmp/sqimg/demos.hdf5 --config.train.num_steps=$STEPS --config.train.time_limit_s=$LIMIT \
  --config.eval.every_steps=0 --config.train.checkpoint_every=$((STEPS / 2)) ${BATCH:+--config.train.batch_size=$BATCH} \
  --config.policy.compute_dtype=bfloat16 --config.eval.robosuite.n_workers=16 --deadline_s=$((585 - SECONDS)) \
  --eval_s=230 $EXTRA --workdir=/tmp/sqimg/w --result=$OUT/square_image_cnn.json --commit=$SHA >> $OUT/square_image.log 2>&1
tr '\r' '\n' < $OUT/square_image.log | grep -v -i warn | grep -v "^$" | grep -v "^robosuite:\|^train:" | tail -8
for bar in train robosuite; do tr '\r' '\n' < $OUT/square_image.log | grep "^$bar:" | tail -1; done
cp /tmp/sqimg/w/train_summary.json $OUT/ 2>/dev/null
# EARLIER=1: once the result is written, the other checkpoint the run kept (the earliest; max_checkpoints is 2, so
# for a run stopped by LIMIT_S the one saved at the stop) is evaluated on the same 50 test inits (~150 s with 16
# workers): a second point of the learning curve. A call without the time for it says so, and the same command again
# runs it (training and the first evaluation are found done).
if [ "${EARLIER:-0}" = 1 ] && [ -f $OUT/square_image_cnn.json ]; then
  STEP0=$(ls /tmp/sqimg/w/checkpoints | grep -x '[0-9]*' | sort -n | head -1)
  E0=/tmp/sqimg/eval_earlier
  if [ "$STEP0" = "$STEPS" ]; then
    echo "EARLIER=1: no checkpoint before step $STEPS was kept"
  else
    [ ! -f $E0/results.json ] && [ $SECONDS -lt 400 ] && timeout $((590 - SECONDS)) python -m dp_jax.evaluate \
      --workdir=/tmp/sqimg/w --checkpoint=$STEP0 --video_episodes=0 --workers=16 --out=$E0 >> $OUT/square_image.log 2>&1
    [ -f $E0/results.json ] && cp $E0/results.json $OUT/square_image_eval_step$STEP0.json \
      || echo "EARLIER=1: no time left in this call to evaluate step $STEP0; run the same command again"
    tr '\r' '\n' < $OUT/square_image.log | grep "^robosuite:" | tail -1
  fi
fi
# INT8=1: once the result is written, the same 50 test inits again with int8 U-Net kernels (export --quantize=int8)
# in what is left of the call (~130 s needed); the same command again finds the run trained and evaluated.
if [ "${INT8:-0}" = 1 ] && [ -f $OUT/square_image_cnn.json ]; then
  timeout $((590 - SECONDS)) python -m dp_jax.evaluate --workdir=/tmp/sqimg/w --video_episodes=0 --quantize=int8 \
    --out=/tmp/sqimg/eval_int8 >> $OUT/square_image.log 2>&1 && cp /tmp/sqimg/eval_int8/results.json $OUT/square_image_int8_eval.json
  tr '\r' '\n' < $OUT/square_image.log | grep "^checkpoint" | tail -1
fi
echo "done at $SECONDS s"
