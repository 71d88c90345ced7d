#!/bin/bash
# One device call (~7 min): Square and Lift low-dim from 200 scripted demos each, trained (bf16) and evaluated in
# robosuite with 16 workers, then the exported two-view latency (bf16 DDIM 16 at 96x96, unroll 1) with a kernel
# trace, with XLA's default GEMMs and with cuBLAS for all of them, and from the patched tree in .ab if there is one.
# Carry: .gl .whl_min .carry_rs .carry/{square,lift}_lowdim_200_f32.{hdf5,json} (36 MB; .ab too if present; see
# benchmarks/GPU.md; .gl holds the libEGL/libglvnd debs the image lacks).
# Usage: bash benchmarks/gpu/robomimic_lowdim.sh SHA [TRAIN_END_S] [SQUARE_STEPS] [LIFT_STEPS]
SHA=$1; END=${2:-260}; SQ=${3:-20000}; LIFT=${4:-10000}; ROOT=$PWD
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$ROOT PYTHONUNBUFFERED=1 || exit
nvidia-smi --query-gpu=name --format=csv,noheader
for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig
V=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json; [ -f $V ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$V
mkdir -p /tmp/rs && python3 -m zipfile -e .carry_rs/robosuite_py312.zip /tmp/rs || exit
export DP_JAX_ROBOSUITE_PYTHON=$ROOT/.carry_rs/rspython MUJOCO_GL=egl
run() {  # config-file variant steps
  echo "=== $1 at $SECONDS s"
  timeout $((END - SECONDS)) python benchmarks/robomimic_score.py --config=configs/$1.py:$2 \
    --config.dataset.path=.carry/${1}_lowdim_200_f32.hdf5 --config.train.num_steps=$3 \
    --config.eval.every_steps=$(($3 / 2)) --config.train.checkpoint_every=$(($3 / 2)) \
    --config.policy.compute_dtype=bfloat16 --config.eval.robosuite.n_workers=16 \
    --workdir=/tmp/$1 --result=$OUT/${1}_lowdim_cnn.json --commit=$SHA 2>&1 \
    | grep -v -i warn | awk '!/^step [0-9]+: loss/ || /^step [0-9]*[05]000: loss/' | grep -v '"seeds"' | tail -22
  [ -f $OUT/${1}_lowdim_cnn.json ] || for d in /tmp/$1/eval_*; do cp $d/results.json $OUT/${1}_$(basename $d).json 2>/dev/null; done
}
run square lowdim $SQ  # dp_jax.train checks the robosuite worker first: a broken setup fails in seconds
END=$((END + 120)) run lift robomimic_lowdim $LIFT
A="--samplers=ddim16 --dtypes=bfloat16 --calls=200 --throughput_batch=0 --sizes=96x96 --unrolls=1 --trace --commit=$SHA"
for FLAGS in "" "--xla_gpu_enable_triton_gemm=false"; do  # XLA's Triton GEMMs, then cuBLAS for every GEMM
  echo "=== latency at $SECONDS s, XLA_FLAGS=$FLAGS"
  XLA_FLAGS=$FLAGS timeout 75 python benchmarks/infer_latency.py $A --out=$OUT/lat${FLAGS:+_cublas}.json 2>&1 \
    | grep -v -i warn | grep "p50\|ms x\|stream\|Error"
done
if [ -d .ab ]; then  # A/B: the same latency run from a patched copy of the tree (benchmarks/GPU.md says how to make it)
  echo "=== latency of .ab at $SECONDS s"
  timeout 75 python .ab/benchmarks/infer_latency.py $A --out=$OUT/lat_ab.json 2>&1 | grep -v -i warn \
    | grep "p50\|ms x\|stream\|Error"
fi
echo "done at $SECONDS s"
