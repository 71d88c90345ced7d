"""Batched closed-loop rollouts as one compiled program: policy sampling, observation stacking and physics.

A simulator written in JAX (MJX Push-T, MJX Lift) describes one environment with pure functions (`BatchedEnv`);
`rollout` vmaps them over N episodes and runs the whole episode as two nested `lax.scan`s: an outer one over
action chunks (one policy call each, every Ta steps) and an inner one over the Ta env steps of a chunk. Only the
per-step rewards (and optional video frames) are kept, so episode length costs no memory beyond them.

dp_jax imports no simulator: the env functions come from the caller.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

import dp_jax
from dp_jax.policy import DiffusionPolicy

State = Any


@dataclasses.dataclass(frozen=True)
class BatchedEnv:
    """One environment as pure functions; `rollout` batches them with vmap.

    step:    (state, action (Da,) in the dataset's units) -> state, one control period
    observe: state -> {obs key: per-step raw observation}, the keys the policy reads (uint8 images, float low-dim)
    reward:  state -> (reward () float32, success () bool)
    render:  optional state -> (H, W, 3) uint8 frame for videos
    """

    step: Callable[[State, jax.Array], State]
    observe: Callable[[State], dict]
    reward: Callable[[State], tuple[jax.Array, jax.Array]]
    render: Callable[[State], jax.Array] | None = None


def rollout(
    policy: DiffusionPolicy, params, env: BatchedEnv, init_states: State, rng: jax.Array, num_steps: int, **kwargs
) -> dict:
    """make_rollout(policy, env, num_steps, **kwargs)(params, init_states, rng): compiles on every call."""
    return make_rollout(policy, env, num_steps, **kwargs)(params, init_states, rng)


def make_rollout(
    policy: DiffusionPolicy,
    env: BatchedEnv,
    num_steps: int,
    latency_steps: int = 0,
    video_episodes: int = 0,
    sampler: str | None = None,
    num_inference_steps: int | None = None,
) -> Callable:
    """A jitted `(params, init_states, rng) -> result` running N episodes of num_steps env steps in lock-step.

    init_states: a batched state (leading axis N); keep the returned function to reuse its compilation.

    The policy sees the last To observations (the first one repeated To times at reset, as the reference's
    multi-step wrapper does); with latency_steps = L it sees the To observations before the latest L, as a policy
    whose observations arrive L control periods late would. Every Ta steps it samples a new action chunk and the
    env executes its Ta actions.

    Returns {"reward": (N, num_steps) float32, "success": (N, num_steps) bool} and, with video_episodes = k,
    "frames": (num_steps + 1, k, H, W, 3) uint8 (the first frame is the reset state).
    """
    to, ta = policy.n_obs_steps, policy.n_action_steps
    n_chunks = math.ceil(num_steps / ta)
    step = jax.vmap(env.step)
    observe = jax.vmap(env.observe)
    reward = jax.vmap(env.reward)
    render = (
        (lambda s: jax.vmap(env.render)(jax.tree.map(lambda x: x[:video_episodes], s))) if video_episodes else None
    )

    def run(params, init_states, rng):
        obs0 = observe(init_states)
        # History of the last To + L observations, oldest first.
        history = {k: jnp.repeat(v[:, None], to + latency_steps, axis=1) for k, v in obs0.items()}

        def env_step(carry, action):
            states, history = carry
            states = step(states, action)
            obs = observe(states)
            history = {k: jnp.concatenate([h[:, 1:], obs[k][:, None]], axis=1) for k, h in history.items()}
            out = reward(states)
            if render is not None:
                out = out + (render(states),)
            return (states, history), out

        def chunk(carry, key):
            _, history = carry
            obs = {k: h[:, :to] for k, h in history.items()}
            actions = policy.predict_action(
                params, obs, key, sampler=sampler, num_inference_steps=num_inference_steps
            )
            return jax.lax.scan(env_step, carry, jnp.swapaxes(actions["action"], 0, 1))

        keys = jax.random.split(rng, n_chunks)
        _, outs = jax.lax.scan(chunk, (init_states, history), keys)
        # outs: (n_chunks, Ta, N, ...) -> (N, num_steps, ...)
        flat = [o.reshape(n_chunks * ta, *o.shape[2:])[:num_steps] for o in outs]
        result = {"reward": jnp.swapaxes(flat[0], 0, 1), "success": jnp.swapaxes(flat[1], 0, 1)}
        if render is not None:
            result["frames"] = jnp.concatenate([render(init_states)[None], flat[2]], axis=0)
        return result

    return dp_jax.sim_jit(run)  # MJX inside: simulator compile options


def summarize(result: dict) -> dict:
    """Per-episode max reward and success (max over steps), and their means: the paper's mean_score metric."""
    max_reward = jnp.max(result["reward"], axis=1)
    success = jnp.any(result["success"], axis=1)
    return {
        "mean_score": float(jnp.mean(max_reward)),
        "success_rate": float(jnp.mean(success)),
        "n_episodes": int(max_reward.shape[0]),
        "episode_max_reward": [float(x) for x in max_reward],
        "episode_success": [bool(x) for x in success],
    }
