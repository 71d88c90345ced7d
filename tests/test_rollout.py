"""dp_jax.rollout against a plain Python loop on a toy environment, and on MJX Push-T."""

import jax
import jax.numpy as jnp
import numpy as np

from configs import pusht
from dp_jax import normalizer, rollout
from dp_jax.policy import DiffusionPolicy

TO, TA = 2, 8


def _policy():
    c = pusht.get_config("smoke")
    rng = np.random.default_rng(0)
    stats = {
        "obs": normalizer.fit_limits(rng.uniform(0, 512, (50, 20))),
        "action": normalizer.fit_limits(rng.uniform(0, 512, (50, 2))),
    }
    policy = DiffusionPolicy.from_config(c, stats, action_dim=2)
    params = policy.init(jax.random.PRNGKey(0), {"obs": jnp.zeros((1, TO, 20))})
    return policy, params


# A toy point mass: the state moves halfway to the action each step; the observation tiles the position and the
# step counter, so stacking and latency mistakes show up in the actions the policy produces.
def _toy_env():
    def step(s, a):
        return {"pos": s["pos"] + 0.5 * (a - s["pos"]), "t": s["t"] + 1}

    def observe(s):
        return {"obs": jnp.concatenate([jnp.tile(s["pos"], 9), s["t"][None].astype(jnp.float32) * jnp.ones(2)])}

    def reward(s):
        r = 1.0 - jnp.linalg.norm(s["pos"] - 256.0) / 512.0
        return r.astype(jnp.float32), r > 0.9

    return rollout.BatchedEnv(step=step, observe=observe, reward=reward)


def _python_loop(policy, params, env, init, rng, num_steps, latency):
    """The protocol written out step by step: obs history of To + L, policy every Ta steps."""
    n_chunks = -(-num_steps // TA)
    keys = jax.random.split(rng, n_chunks)
    states = init
    obs = jax.vmap(env.observe)(states)["obs"]
    history = [obs] * (TO + latency)
    rewards = []
    for c in range(n_chunks):
        stacked = jnp.stack(history[:TO], axis=1)
        actions = policy.predict_action(params, {"obs": stacked}, keys[c])["action"]
        for i in range(TA):
            states = jax.vmap(env.step)(states, actions[:, i])
            history = history[1:] + [jax.vmap(env.observe)(states)["obs"]]
            rewards.append(jax.vmap(env.reward)(states)[0])
    return np.stack(rewards, axis=1)[:, :num_steps]


def test_rollout_equals_python_loop_with_and_without_latency():
    policy, params = _policy()
    env = _toy_env()
    init = {"pos": jnp.array([[100.0, 400.0], [300.0, 50.0], [256.0, 256.0]]), "t": jnp.zeros(3, jnp.int32)}
    for latency in (0, 3):
        out = rollout.rollout(
            policy, params, env, init, jax.random.PRNGKey(7), num_steps=20, latency_steps=latency
        )
        assert out["reward"].shape == (3, 20) and out["success"].dtype == jnp.bool_
        want = _python_loop(policy, params, env, init, jax.random.PRNGKey(7), 20, latency)
        np.testing.assert_allclose(out["reward"], want, rtol=1e-5, atol=1e-5)
    # Latency changes what the policy sees, so it changes the trajectory.
    a = rollout.rollout(policy, params, env, init, jax.random.PRNGKey(7), num_steps=20, latency_steps=0)
    b = rollout.rollout(policy, params, env, init, jax.random.PRNGKey(7), num_steps=20, latency_steps=3)
    assert not np.allclose(a["reward"][:, 8:], b["reward"][:, 8:])


def test_summarize_is_mean_of_per_episode_max():
    result = {
        "reward": jnp.array([[0.1, 0.5, 0.2], [0.0, 0.0, 1.0]]),
        "success": jnp.array([[False, False, False], [False, False, True]]),
    }
    s = rollout.summarize(result)
    assert s["mean_score"] == np.float32(0.75) and s["success_rate"] == 0.5
    assert s["episode_max_reward"] == [np.float32(0.5), 1.0] and s["episode_success"] == [False, True]


def test_mjx_pusht_rollout_observations_frames_and_rewards():
    from envs import pusht_reference
    from envs.pusht_mjx import physics, task

    policy, params = _policy()
    env = task.pusht_env("keypoint", video_size=64)
    seeds = [100000, 100001]
    # Observation at reset equals the reference adapter's keypoint observation of the same state.
    init = physics.reset_from_seeds(seeds)
    obs = jax.vmap(env.observe)(init)["obs"]
    want = pusht_reference.keypoint_obs_from_state(np.asarray(physics.get_state5(init)))
    np.testing.assert_allclose(obs, want, atol=1e-3)
    out = rollout.rollout(policy, params, env, init, jax.random.PRNGKey(0), num_steps=10, video_episodes=2)
    assert out["frames"].shape == (11, 2, 64, 64, 3) and out["frames"].dtype == jnp.uint8
    # Reward at every step is gym-pusht's: clip(coverage / 0.95) of the block pose reached.
    assert np.all((0 <= out["reward"]) & (out["reward"] <= 1))
