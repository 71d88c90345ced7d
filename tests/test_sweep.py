"""dp_jax.sweep: the grid evaluation on a toy env (rows, determinism, Ta used, compiled-program reuse), the
report writers, and the command on a smoke checkpoint in MJX Push-T (outputs, one-line errors)."""

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import pusht
from dp_jax import normalizer, rollout, sweep
from dp_jax.policy import DiffusionPolicy

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
TO = 2


def _random_params(policy, seed):
    """Parameters of the policy's shapes drawn with numpy (scaled like a fan-in init): flax's init takes ~20-40 s
    of op-by-op dispatch or compilation of the U-Net on a loaded 2-core CPU, this takes milliseconds."""
    shapes = jax.eval_shape(policy.init, jax.random.PRNGKey(0), {"obs": jnp.zeros((1, TO, 20))})
    rng = np.random.default_rng(seed)

    def draw(path, s):
        name = jax.tree_util.keystr(path)
        if name.endswith("['scale']"):
            return jnp.ones(s.shape, s.dtype)
        if name.endswith("['bias']"):
            return jnp.zeros(s.shape, s.dtype)
        fan_in = max(1, math.prod(s.shape[:-1]))
        return jnp.asarray(rng.normal(0.0, 1.0 / math.sqrt(fan_in), s.shape), s.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def _policy():
    c = pusht.get_config("smoke")
    c.policy.unet.down_dims, c.policy.unet.n_groups = (16, 32), 4  # compiles in about half the smoke U-Net's time
    rng = np.random.default_rng(0)
    stats = {
        "obs": normalizer.fit_limits(rng.uniform(0, 512, (50, 20))),
        "action": normalizer.fit_limits(rng.uniform(0, 512, (50, 2))),
    }
    policy = DiffusionPolicy.from_config(c, stats, action_dim=2)
    return policy, _random_params(policy, 0), _random_params(policy, 1)


def _toy_env():
    """A point mass moving halfway to each action; reward in [0, 1] from its distance to the centre; 16x16 frames."""

    def step(s, a):
        return {"pos": s["pos"] + 0.5 * (a - s["pos"]), "t": s["t"] + 1}

    def observe(s):
        return {"obs": jnp.concatenate([jnp.tile(s["pos"], 9), s["t"][None].astype(jnp.float32) * jnp.ones(2)])}

    def reward(s):
        r = jnp.clip(1.0 - jnp.linalg.norm(s["pos"] - 256.0) / 362.0, 0.0, 1.0)
        return r.astype(jnp.float32), r > 0.9

    def render(s):
        return jnp.full((16, 16, 3), jnp.clip(s["pos"][0] / 2, 0, 255), jnp.uint8)

    return rollout.BatchedEnv(step=step, observe=observe, reward=reward, render=render)


def _init_states(n=4):
    pos = jnp.asarray(np.random.default_rng(1).uniform(0, 512, (n, 2)), jnp.float32)
    return {"pos": pos, "t": jnp.zeros(n, jnp.int32)}


def test_evaluate_grid_rows_determinism_and_action_steps(monkeypatch, tmp_path):
    policy, params_a, params_b = _policy()
    env, init = _toy_env(), _init_states()
    traced = []  # (Ta of the policy called, actions it returned) each time a rollout program is traced
    original = DiffusionPolicy.predict_action

    def spy(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        traced.append((self.n_action_steps, out["action"].shape[1]))
        return out

    monkeypatch.setattr(DiffusionPolicy, "predict_action", spy)
    loads = []
    params_by_step = {10: params_a, 20: lambda: loads.append(20) or params_b}  # the second one loaded lazily
    cache = sweep.RolloutCache(policy, env, num_steps=12)
    seen = []
    rows = sweep.evaluate_grid(
        policy, params_by_step, env, init, 12, seeds=[0], action_steps=[2, 4], cache=cache, on_row=seen.append
    )
    # 2 checkpoints x 2 Ta, checkpoint outermost; the grid values and the policy's own sampler in every row.
    assert [(r["step"], r["action_steps"]) for r in rows] == [(10, 2), (10, 4), (20, 2), (20, 4)]
    assert seen == rows and loads == [20]
    for r in rows:
        assert set(sweep.GRID_KEYS) <= set(r) and r["seed"] == 0 and r["latency_steps"] == 0
        assert (r["sampler"], r["sampler_steps"]) == (policy.sampler, policy.num_inference_steps)
        assert 0.0 <= r["mean_score"] <= 1.0 and 0.0 <= r["success_rate"] <= 1.0 and r["n_episodes"] == 4
        assert r["policy_calls"] == math.ceil(12 / r["action_steps"]) and r["wall_s"] > 0
    # One compiled program per Ta, reused for the second checkpoint; each traced with the Ta it was asked for.
    assert cache.compiles == 2 and sorted(traced) == [(2, 2), (4, 4)]
    assert [r["compile_s"] > 0 for r in rows] == [True, True, False, False]
    assert rows[0]["mean_score"] != rows[1]["mean_score"], "Ta=2 and Ta=4 should give other trajectories"

    # Same setting and seed -> the same score; a new seed reuses the compiled programs.
    again = sweep.evaluate_grid(
        policy, {10: params_a}, env, init, 12, seeds=[0, 1], action_steps=[2, 4], cache=cache
    )
    assert cache.compiles == 2 and len(traced) == 2
    assert [(r["action_steps"], r["seed"]) for r in again] == [(2, 0), (2, 1), (4, 0), (4, 1)]
    assert again[0]["mean_score"] == rows[0]["mean_score"] and again[2]["mean_score"] == rows[1]["mean_score"]
    assert again[0]["mean_score"] != again[1]["mean_score"], "another seed should draw other sampling noise"
    # ... and the score of a plain rollout with that Ta and seed.
    direct = rollout.rollout(
        dataclasses.replace(policy, n_action_steps=4), params_a, env, init, jax.random.PRNGKey(0), 12
    )
    assert rollout.summarize(direct)["mean_score"] == pytest.approx(rows[1]["mean_score"], abs=1e-6)

    # The grid video: the best and worst setting (here: the two checkpoints at Ta=2, one compiled program with
    # frames), 2 episodes each side by side, one row of tiles per setting under its caption.
    ta2 = [r for r in rows if r["action_steps"] == 2]
    shown = sweep.write_grid_video(cache, params_by_step, init, ta2, tmp_path / "grid.mp4", episodes=2)
    best = max(ta2, key=lambda r: r["mean_score"])
    assert [(s["which"], s["step"]) for s in shown] == [("best", best["step"]), ("worst", 30 - best["step"])]
    assert cache.compiles == 3
    import imageio.v2 as imageio

    video = imageio.get_reader(tmp_path / "grid.mp4")
    assert video.count_frames() == 13 and video.get_meta_data()["size"] == (2 * 16, 2 * (sweep.BANNER_H + 16))


def test_bad_grid_values_are_errors_naming_the_flag_and_limit():
    policy, _, _ = _policy()  # horizon 16, To 2: Ta <= 15; 100 diffusion steps
    cases = {
        "--action_steps=16: Ta must be in [1, 15] (horizon 16 - n_obs_steps 2 + 1)": {"action_steps": [8, 16]},
        "--action_steps=0": {"action_steps": [0]},
        "--sampler_steps=101": {"sampler_steps": [101]},
        "--sampler=euler": {"samplers": ["euler"]},
        "--latency_steps=-1": {"latency_steps": [-1]},
        "--seeds=-3": {"seeds": [-3]},
    }
    for want, kwargs in cases.items():
        with pytest.raises(ValueError) as e:
            sweep.validate_grid(policy, [0], **kwargs)
        assert str(e.value).startswith(want), str(e.value)
    with pytest.raises(ValueError, match=r"--seeds=1,x: expected comma-separated integers"):
        sweep.parse_list("seeds", "1,x")
    g = sweep.validate_grid(policy, [5, 5], seeds=[1, 0, 1], action_steps=[15, 1])
    assert g.steps == (5,) and g.seeds == (1, 0) and g.action_steps == (15, 1) and g.size == 4


def test_plots_and_table_from_rows(tmp_path):
    rows = [
        {
            "step": step, "seed": seed, "action_steps": ta, "latency_steps": 0, "sampler": "ddim", "sampler_steps": 16,
            "mean_score": 0.1 + step / 1e5 + 0.01 * seed - 0.01 * ta, "success_rate": 0.0, "score_sem": 0.01,
            "n_episodes": 8, "num_steps": 10, "policy_calls": 1, "wall_s": 0.1, "compile_s": 0.0,
        }
        for step in (1000, 5000, 20000) for ta in (2, 8) for seed in (0, 1)
    ]  # fmt: skip
    paths = sweep.write_plots(rows, tmp_path, n_episodes=8)
    # Step and Ta have several values (seeds are not an axis): two plots, one line per other setting.
    assert sorted(p.name for p in paths) == ["score_vs_action_steps.png", "score_vs_step.png"]
    specs = {s["file"]: s for s in sweep.plot_specs(rows, 8)}
    assert [s["label"] for s in specs["score_vs_step.png"]["series"]] == ["Ta=2", "Ta=8"]
    s = specs["score_vs_action_steps.png"]["series"][0]
    assert s["x"] == [2, 8] and s["lo"][0] < s["y"][0] < s["hi"][0]
    from PIL import Image

    assert Image.open(paths[0]).size == (960, 560)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary file left"
    best, worst = sweep.best_and_worst(rows)
    assert (best["step"], best["action_steps"]) == (20000, 2) and (worst["step"], worst["action_steps"]) == (
        1000,
        8,
    )


def _run(*args, timeout=300):
    return subprocess.run(
        [sys.executable, *args], check=False, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def smoke_workdir(tmp_path_factory, write_untrained_checkpoint):
    """Checkpoints at steps 5 and 10 of an untrained smoke policy with a smaller U-Net (compiles faster)."""
    config = pusht.get_config("smoke")
    config.policy.unet.down_dims, config.policy.unet.n_groups = (16, 32), 4
    return write_untrained_checkpoint(tmp_path_factory.mktemp("sweep") / "run", config, steps=(5, 10))


def _one_line_error(r) -> str:
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [l for l in r.stderr.strip().splitlines() if not l.startswith(("I1", "W1", "Failed to import"))]
    assert len(lines) == 1, r.stderr[-2000:]
    return lines[0]


def test_sweep_command_writes_json_markdown_and_plots(smoke_workdir, tmp_path):
    out = tmp_path / "sweep"
    r = _run(
        "-m", "dp_jax.sweep", f"--workdir={smoke_workdir}", "--seeds=0,1", "--num_episodes=2", "--max_steps=8",
        "--video_episodes=0", f"--out={out}",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["complete"] and doc["env"] == "pusht_mjx" and doc["compiles"] == 1
    assert {"device", "jax_version", "date"} <= set(doc) and doc["jax_version"] == jax.__version__
    assert [(r["step"], r["seed"]) for r in doc["rows"]] == [(5, 0), (5, 1), (10, 0), (10, 1)]
    for row in doc["rows"]:
        assert (row["action_steps"], row["latency_steps"], row["sampler"], row["sampler_steps"]) == (
            8,
            0,
            "ddim",
            4,
        )
        assert 0.0 <= row["mean_score"] <= 1.0 and row["n_episodes"] == 2 and row["wall_s"] > 0
    md = (out / "sweep.md").read_text()
    assert md.count("| ddim | 4 |") == 2 + 4  # two settings, four cells
    assert sorted(p.name for p in out.iterdir()) == ["score_vs_step.png", "sweep.json", "sweep.md"]
    assert "best:  step=" in r.stdout and str(out / "sweep.json") in r.stdout


def test_sweep_command_bad_values_are_one_line(smoke_workdir):
    line = _one_line_error(_run("-m", "dp_jax.sweep", f"--workdir={smoke_workdir}", "--action_steps=4,16"))
    assert "--action_steps=16" in line and "15" in line and "horizon 16" in line
    with pytest.raises(ValueError, match=r"--checkpoints: no checkpoint at step 7 .*\(have: 5, 10\)"):
        sweep.run_sweep(smoke_workdir, checkpoints="5,7")
    assert not (smoke_workdir / "sweep").exists()
