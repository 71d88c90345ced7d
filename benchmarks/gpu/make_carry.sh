#!/bin/bash
# Builds the git-ignored folders the GPU scripts carry; a fresh checkout has none of them. Run on the development
# machine, in the repository root, with network; each folder is skipped when it already exists.
#   .whl       every wheel the Push-T and robomimic rows import that the GPU image lacks (~27 MB)
#   .whl_min   ml-collections and tensorboardX only: enough for robomimic, latency and two-view train_ab (0.2 MB)
#   .whl_perf  .whl_min plus zarr and its dependencies: the training-throughput rows (~10 MB)
#   .whl_mjx   MuJoCo 4 and MJX for MJX evaluations (~18 MB)
#   .gl        the libEGL / libglvnd debs robosuite's EGL rendering needs (~0.4 MB)
#   .carry     Push-T subsets from ../shared: keypoint (1.2 MB) and image (17 MB) zarrs
#   .carry_rs  robosuite 1.5.2 + MuJoCo 3.3 for Python 3.12 as one zip, its assets pruned to the files Lift and
#              Square open (benchmarks/gpu/robosuite_assets.txt), plus the rspython wrapper (~25 MB)
#   .carry_sq  the 200 Square expert demos of square_image.sh, simulated here without images (seed 1000, ~8 min
#              with 2 workers; 38 MB): the GPU machine only renders them (make_demos --images_from). Recorded
#              with .carry_rs's MuJoCo 3.3.0 in a venv of its own: 3.3.0 rejects the models 3.3.7 writes
# Usage: bash benchmarks/gpu/make_carry.sh [FOLDER ...]   (default: all of them)
set -eo pipefail
cd "$(git rev-parse --show-toplevel)"
PY=${PYTHON:-python3}
WANT=${*:-whl whl_min whl_perf whl_mjx gl carry carry_rs carry_sq}
exclude() { grep -qx "/$1/" .git/info/exclude 2>/dev/null || echo "/$1/" >> .git/info/exclude; }
download() {  # folder, then requirement specifiers: cp312 manylinux wheels, no dependencies
  local dir=$1; shift
  $PY -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d "$dir.tmp" "$@"
  mv "$dir.tmp" "$dir"
}
MIN=(ml-collections==1.1.0 tensorboardX==2.6.5)
ZARR=(zarr==3.1.6 numcodecs==0.16.6 donfig==0.8.1.post1 google-crc32c==1.9.1 flatbuffers)
PUSHT=(gym-pusht==0.1.8 gymnasium==1.4.0 farama-notifications==0.0.6 pymunk==6.11.1 cffi shapely==2.2.0 pygame==2.6.1)
carry_rs() {  # robosuite for the GPU image's Python 3.12 (which has numpy, scipy, numba, opencv and Pillow)
  local tmp; tmp=$(mktemp -d)
  $PY -m pip install -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --target "$tmp/rs" robosuite==1.5.2 mujoco==3.3.0 mink==0.0.5 qpsolvers==4.13.0 quadprog==0.1.14 \
    termcolor==3.4.0 PyOpenGL==3.1.9 glfw==2.11.1 absl-py==2.5.1 etils==1.15.0 tqdm typing_extensions
  (cd "$tmp/rs/robosuite/models/assets" && find . -type f | sed 's|^\./||' \
    | grep -vxFf "$OLDPWD/benchmarks/gpu/robosuite_assets.txt" | tr '\n' '\0' | xargs -0 rm)
  rm -rf "$tmp/rs/bin"; find "$tmp/rs" -depth \( -name __pycache__ -o -name .mypy_cache \) -exec rm -rf {} +
  mkdir "$tmp/out" && (cd "$tmp/rs" && $PY -m zipfile -c "$tmp/out/robosuite_py312.zip" ./*)
  printf '#!/bin/bash\nPYTHONPATH=/tmp/rs${PYTHONPATH:+:$PYTHONPATH} exec python3 "$@"\n' > "$tmp/out/rspython"
  chmod +x "$tmp/out/rspython" && mv "$tmp/out" .carry_rs && rm -rf "$tmp"
}
for f in $WANT; do
  [[ " whl whl_min whl_perf whl_mjx gl carry carry_rs carry_sq " == *" $f "* ]] \
    || { echo "unknown folder '$f' (want: whl whl_min whl_perf whl_mjx gl carry carry_rs carry_sq)"; exit 2; }
done
for f in $WANT; do
  [ -e ".$f" ] && { echo ".$f exists; skipped"; continue; }
  mkdir -p .git/info; exclude ".$f"
  echo "building .$f"
  case $f in
    whl) download .whl "${MIN[@]}" "${ZARR[@]}" "${PUSHT[@]}" ;;
    whl_min) download .whl_min "${MIN[@]}" ;;
    whl_perf) download .whl_perf "${MIN[@]}" "${ZARR[@]}" ;;
    whl_mjx) download .whl_mjx mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 trimesh==5.2.4 ;;
    gl) mkdir -p .gl.tmp && (cd .gl.tmp && apt-get download -q libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 \
          libgles2) && mv .gl.tmp .gl ;;
    carry) $PY - <<'PY'
from dp_jax.data.replay_buffer import load_zarr_replay_buffer as load, save_zarr_replay_buffer as save
src = "../shared/data/pusht/pusht_cchi_v7_replay.zarr"
save(".carry.tmp/pusht_keypoint.zarr", load(src, keys=["action", "state", "keypoint"]), overwrite=True)
save(".carry.tmp/pusht_image.zarr", load(src, keys=["action", "state", "img"]), overwrite=True)
PY
      mv .carry.tmp .carry ;;
    carry_rs) carry_rs ;;
    carry_sq) rm -rf .carry_sq.tmp && $PY -m venv .carry_sq.tmp/venv \
          && .carry_sq.tmp/venv/bin/pip install -q robosuite==1.5.2 mujoco==3.3.0 "numpy<2" h5py tqdm \
          && DP_JAX_ROBOSUITE_PYTHON=$PWD/.carry_sq.tmp/venv/bin/python $PY tools/make_demos.py --task=square --n=200 \
             --seed=1000 --workers=2 --out=.carry_sq.tmp/square_lowdim.hdf5 \
          && rm -rf .carry_sq.tmp/venv && mv .carry_sq.tmp .carry_sq ;;
  esac
done
