#!/bin/bash
# ~60 s, and only as the FIRST call of a freshly started machine: does one process rendering first keep the noise
# frames away from 16 envs made at once? In sessions 28 and 29 every fresh machine's first 16-process evaluation
# rendered noise frames (an offscreen buffer read back undrawn) and rendering them again cured only 12-28%; later
# 16-process renderings on the same machine were clean, and 1 or 4 processes never showed it (but only ever ran after
# 16 had). Here, on the fresh machine: (1) the evaluation image check with 1 worker, 1 episode of 24 steps; (2) the
# same check with 16 workers, 16 episodes (benchmarks/robosuite_eval_image_check.py), where the evaluation abandons a
# run that saw noise and runs the episode again after the others (up to twice; envs/robosuite_eval.py). (2) with no
# reruns means a one-process rendering first is a cure the evaluation can apply itself; reruns and no noise frames
# left in the scored runs mean running again is the cure (the default since session 30); noise left means neither
# is. It also lists the NVIDIA
# shader cache directories and the user (by NVIDIA's driver documentation the disk cache is off for root by default),
# to rule that cause in or out.
# Carry: .gl .whl_min .carry_rs (~25 MB). Writes $OUT/prime_check.json.
# Usage: bash benchmarks/gpu/prime_check.sh SHA
SHA=$1
[[ $SHA =~ ^[0-9a-f]{7,40}$ ]] || { echo "usage: prime_check.sh SHA (got: $*)"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_min/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 || exit
. benchmarks/gpu/robosuite_env.sh
caches() { ls -d ~/.nv/GLCache ~/.cache/nvidia/GLCache 2>/dev/null | tr '\n' ' '; }
echo "user $(id -un); shader caches before: [$(caches)]"
check() { timeout 90 python benchmarks/robosuite_eval_image_check.py --workers=$1 --episodes=$1 --steps=24 \
  --out=/tmp/prime_$1.json 2>&1 | grep "noise frames"; }
check 1; check 16
echo "shader caches after: [$(caches)]"
python3 - "$SHA" "$(id -un)" "$(caches)" "$(nvidia-smi --query-gpu=name --format=csv,noheader)" <<'EOF'
import datetime, json, os, sys
sha, user, caches, card = sys.argv[1:]
runs = []
for workers in (1, 16):
    try:
        runs.append(json.load(open(f"/tmp/prime_{workers}.json")))
    except FileNotFoundError:
        runs.append({"workers": workers, "error": "no report (the check failed or timed out)"})
out = {"device": card.strip(), "commit": sha, "date": datetime.date.today().isoformat(), "user": user,
       "shader_caches_after": caches.split(), "script": "benchmarks/gpu/prime_check.sh", "runs": runs}
json.dump(out, open(os.path.join(os.environ["OUT"], "prime_check.json"), "w"), indent=1)
for r in runs:
    print(f"{r['workers']} workers:", r.get("error") or f"{r['noise_reruns']} runs abandoned for noise, "
          f"{r['noisy_frames']} noise frames reached the policy in the scored runs, {r['rerendered_frames']} rendered again")
EOF
