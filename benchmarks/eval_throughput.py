r"""Closed-loop evaluation throughput: MJX Push-T (one compiled program) against the gym-pusht loop.

  python benchmarks/eval_throughput.py [--episodes=1024] [--steps=300] [--reference_episodes=16] \
      [--sampler=ddim --sampler_steps=16] [--out=eval_throughput.json] [--commit=SHA]

Both sides run the same keypoint CNN policy (the paper's 65.8M U-Net; freshly initialised weights: speed does not
depend on their values) with To=2, Ta=8. The MJX figure is wall-clock for all episodes including compilation; the
reference figure is gym-pusht stepped on the host with the policy batched over its episodes, as dp_jax.evaluate
does, measured in the same run on the same machine.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import app, flags

from configs import pusht
from dp_jax import normalizer, rollout, train
from dp_jax.evaluate import PolicyFn
from dp_jax.policy import DiffusionPolicy

_EPISODES = flags.DEFINE_integer("episodes", 1024, "MJX episodes, all in one program.")
_STEPS = flags.DEFINE_integer("steps", 300, "Env steps per episode.")
_REFERENCE_EPISODES = flags.DEFINE_integer("reference_episodes", 16, "gym-pusht episodes for the baseline.")
_SAMPLER = flags.DEFINE_enum("sampler", "ddim", ["ddpm", "ddim"], "Sampler.")
_SAMPLER_STEPS = flags.DEFINE_integer("sampler_steps", 16, "Denoising steps per policy call.")
_VARIANT = flags.DEFINE_string("variant", "keypoint", "configs/pusht.py variant.")
_OUT = flags.DEFINE_string("out", None, "JSON output path.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")

# Push-T's workspace, for normalizer statistics that span it (pixels).
_PIXEL_RANGE = np.array([[0.0], [512.0]])


def make_policy(variant: str, sampler: str, sampler_steps: int):
    config = pusht.get_config(variant)
    config.diffusion.sampler, config.diffusion.num_inference_steps = sampler, sampler_steps
    stats = {k: normalizer.fit_limits(np.repeat(_PIXEL_RANGE, d, axis=1)) for k, d in (("obs", 20), ("action", 2))}
    policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0), {"obs": jax.numpy.zeros((1, config.n_obs_steps, 20))})
    return config, policy, params


def main(argv):
    del argv
    from envs import pusht_reference
    from envs.pusht_mjx import physics, task

    config, policy, params = make_policy(_VARIANT.value, _SAMPLER.value, _SAMPLER_STEPS.value)
    seeds = list(range(100_000, 100_000 + _EPISODES.value))

    t0 = time.perf_counter()
    run = rollout.make_rollout(policy, task.pusht_env("keypoint"), _STEPS.value)
    init = physics.reset_from_seeds(seeds)
    out = run(params, init, jax.random.PRNGKey(1))
    jax.block_until_ready(out["reward"])
    wall = time.perf_counter() - t0
    t0 = time.perf_counter()  # a second run: the compiled program alone
    out = run(params, init, jax.random.PRNGKey(2))
    jax.block_until_ready(out["reward"])
    wall_warm = time.perf_counter() - t0
    env_steps = _EPISODES.value * _STEPS.value

    ref_seeds = seeds[: _REFERENCE_EPISODES.value]
    policy_fn = PolicyFn(policy, params, len(ref_seeds), jax.random.PRNGKey(3))
    policy_fn(
        {"obs": np.zeros((len(ref_seeds), config.n_obs_steps, 20), np.float32)}
    )  # compile outside the timing
    t0 = time.perf_counter()
    ref = pusht_reference.evaluate_pusht(policy_fn, ref_seeds, "keypoint", max_steps=_STEPS.value, progress=False)
    ref_wall = time.perf_counter() - t0
    ref_steps = int(sum(ref["episode_steps"]))

    result = {
        **train.provenance(_COMMIT.value),
        "policy": f"pusht {_VARIANT.value} unet (random weights), {_SAMPLER.value} {_SAMPLER_STEPS.value} steps",
        "episodes": _EPISODES.value,
        "steps": _STEPS.value,
        f"wall_s_{_EPISODES.value}x{_STEPS.value}": wall,
        "wall_s_compiled": wall_warm,
        "env_steps_per_s": env_steps / wall,
        "env_steps_per_s_compiled": env_steps / wall_warm,
        "reference_episodes": len(ref_seeds),
        "reference_env_steps": ref_steps,
        "reference_env_steps_per_s": ref_steps / ref_wall,
        "speedup_vs_reference": (env_steps / wall) / (ref_steps / ref_wall),
    }
    print(json.dumps(result, indent=2))
    if _OUT.value:
        Path(_OUT.value).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    app.run(main)
