#!/bin/bash
# ~40 s once per machine: do robosuite's camera images depend on how the env started? benchmarks/robosuite_render_check.py
# makes 16 envs at once in fresh processes (the evaluation's first round), then the same seeds one at a time, and renders
# the later envs' states as the demos are rendered; it prints the pixel differences. Carry: .gl .carry_rs (~24 MB).
# square_image.sh runs it itself; alone it fits a short call, e.g. before conv_impl_ab.sh (carry .gl .whl_min .carry_rs).
# Also writes process 0's images next to the JSON (<name>_frames.npz, ~1 MB). Further arguments go to the script.
# Usage: bash benchmarks/gpu/render_check.sh [JSON_OUT (default $OUT/render_check.json)] [--workers=N ...]
JSON=${1:-$OUT/render_check.json}
. benchmarks/gpu/robosuite_env.sh
timeout 150 $DP_JAX_ROBOSUITE_PYTHON benchmarks/robosuite_render_check.py --out=$JSON --frames=${JSON%.json}_frames.npz "${@:2}" 2>&1 | grep -v "^\[robosuite" \
  | tail -17
