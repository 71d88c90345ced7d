"""The training command end to end on the real Push-T fixture: checkpoint, kill, resume, evaluate, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from configs import pusht
from dp_jax import train

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / ".." / "shared" / "data" / "pusht" / "pusht_small.zarr"
ENV = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")


def _train_cmd(workdir, *overrides):
    return [
        sys.executable,
        "-m",
        "dp_jax.train",
        "--config=configs/pusht.py:smoke",
        f"--workdir={workdir}",
        f"--config.dataset.path={SMALL}",
        *overrides,
    ]


def _run(cmd, timeout=300, **env):
    """Runs cmd with ENV updated by env; a variable given as None is removed."""
    env = {k: v for k, v in dict(ENV, **env).items() if v is not None}
    return subprocess.run(cmd, check=False, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def _finished_steps(workdir: Path) -> list[int]:
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.exists() else []


def test_smoke_train_is_killed_resumes_and_evaluates(tmp_path):
    workdir = tmp_path / "run"
    # 1. Start a long run and kill it (SIGKILL: no cleanup) as soon as its first checkpoint is complete.
    proc = subprocess.Popen(
        _train_cmd(workdir, "--config.train.num_steps=2000"),
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 240
    while not _finished_steps(workdir) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = _finished_steps(workdir)
    assert killed_at and killed_at[-1] < 2000, "the run should have been killed mid-training after a checkpoint"

    # 2. The same command resumes from the latest complete checkpoint, finishes, and rolls the final policy out in
    #    both Push-T simulators (config.eval.envs).
    envs = "--config.eval.envs=('pusht_gym','pusht_mjx')"
    r = _run(_train_cmd(workdir, "--config.train.num_steps=60", "--config.eval.at_end=true", envs))
    assert r.returncode == 0, r.stderr[-2000:]
    final = _finished_steps(workdir)[-1]
    for name, env in ((f"eval_{final}", "pusht_gym"), (f"eval_{final}_pusht_mjx", "pusht_mjx")):
        res = json.loads((workdir / name / "results.json").read_text())
        assert res["env"] == env and res["n_episodes"] == 2, name
        assert f"({env}); results in {workdir / name}" in r.stdout
    assert f"resumed from {workdir / 'checkpoints' / str(killed_at[-1])}" in r.stdout
    assert _finished_steps(workdir)[-1] == max(60, killed_at[-1])
    assert not [p for p in (workdir / "checkpoints").iterdir() if "tmp" in p.name], "temporary checkpoint left"
    summary = json.loads((workdir / "train_summary.json").read_text())
    assert summary["train_steps"] == max(60, killed_at[-1])
    assert (workdir / "tb").is_dir() and any((workdir / "tb").iterdir())

    # 2b. A run stopped during its final evaluation: the same command evaluates what is missing, and only that;
    #     what it compiles lands in the persistent compilation cache under $XDG_CACHE_HOME.
    (workdir / f"eval_{final}" / "results.json").unlink()
    mjx_written = (workdir / f"eval_{final}_pusht_mjx" / "results.json").stat().st_mtime_ns
    cmd = _train_cmd(workdir, "--config.train.num_steps=60", "--config.eval.at_end=true", envs)
    # Not conftest's cache; and every program kept, not only those that took JAX's default 1 s to compile (a fresh
    # clone's CI once compiled this evaluation faster than that and wrote nothing; session 45)
    r = _run(
        cmd,
        XDG_CACHE_HOME=str(tmp_path / "cache"),
        JAX_COMPILATION_CACHE_DIR=None,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert any((tmp_path / "cache" / "dp_jax" / "xla").iterdir()), "nothing in the compilation cache"
    assert (
        "already trained to step" in r.stdout
        and f"(pusht_gym); results in {workdir / f'eval_{final}'}" in r.stdout
    )
    assert json.loads((workdir / f"eval_{final}" / "results.json").read_text())["n_episodes"] == 2
    assert (workdir / f"eval_{final}_pusht_mjx" / "results.json").stat().st_mtime_ns == mjx_written
    assert json.loads((workdir / "train_summary.json").read_text()) == summary, (
        "the training run's summary is kept"
    )

    # 2c. With no time left for the final evaluation (final_eval_by passed), a run leaves it to the next one and
    #     its summary says so; the training run's summary file is left as it was.
    (workdir / f"eval_{final}" / "results.json").unlink()
    config = pusht.get_config("smoke")
    config.dataset.path, config.train.num_steps, config.eval.at_end = str(SMALL), 60, True
    config.eval.envs = ("pusht_gym", "pusht_mjx")
    postponed = train.train_and_evaluate(config, workdir, final_eval_by=0.0)
    assert postponed == dict(summary, final_eval_postponed=True)
    assert not (workdir / f"eval_{final}" / "results.json").exists()
    assert json.loads((workdir / "train_summary.json").read_text()) == summary

    # 3. The evaluation command loads the checkpoint without the config file and rolls out in gym-pusht.
    r = _run([sys.executable, "-m", "dp_jax.evaluate", f"--workdir={workdir}", "--num_episodes=2"])
    assert r.returncode == 0, r.stderr[-2000:]
    step = _finished_steps(workdir)[-1]
    result = json.loads((workdir / f"eval_{step}" / "results.json").read_text())
    assert result["n_episodes"] == 2 and result["seeds"] == [100000, 100001]
    assert 0.0 <= result["mean_score"] <= 1.0
    assert result["mean_score"] == pytest.approx(sum(result["episode_max_reward"]) / 2)
    assert result["first_call_drift"] == 0.0  # the first policy call, made again after the rollouts, is the same
    assert (workdir / f"eval_{step}" / "rollouts.mp4").stat().st_size > 1000
    # The same episodes with int8 U-Net kernels (as `dp_jax.export --quantize=int8` exports them), kept apart.
    eval_cmd = [sys.executable, "-m", "dp_jax.evaluate", f"--workdir={workdir}", "--num_episodes=2"]
    r = _run([*eval_cmd, "--video_episodes=0", "--quantize=int8"])
    assert r.returncode == 0, r.stderr[-2000:]
    quantized = json.loads((workdir / f"eval_{step}_int8" / "results.json").read_text())
    assert quantized["quantize"] == "int8" and result["quantize"] is None
    assert quantized["seeds"] == result["seeds"] and 0.0 <= quantized["mean_score"] <= 1.0
    line = _one_line_error(_run([*eval_cmd, "--workers=4"]))  # worker processes are robosuite's alone
    assert "--workers=4" in line and "robosuite" in line

    # 3b. Resuming with another network shape is one line naming the checkpoint, which is left as it was.
    line = _one_line_error(
        _run(
            _train_cmd(
                workdir, f"--config.train.num_steps={step + 20}", "--config.policy.unet.down_dims=(16,32,64)"
            )
        )
    )
    assert f"checkpoints/{step}" in line and "shape" in line and "another network" in line
    assert _finished_steps(workdir)[-1] == step, "the saved checkpoint must be left as it was"

    # 3c. A run with a time limit stops after its first compiled call, checkpoints there, and its summary adds the
    #     earlier runs' wall-clock (the schedule still spans num_steps: the next run would go on to it).
    previous = json.loads((workdir / "train_summary.json").read_text())
    r = _run(_train_cmd(workdir, f"--config.train.num_steps={step + 20}", "--config.train.time_limit_s=1e-3"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"time limit of 0.001s reached at step {step + 5}" in r.stdout
    assert _finished_steps(workdir)[-1] == step + 5
    summary = json.loads((workdir / "train_summary.json").read_text())
    assert summary["train_steps"] == step + 5 and summary["resumed_from_step"] == step
    assert summary["total_train_wall_s"] == pytest.approx(previous["total_train_wall_s"] + summary["train_wall_s"])

    # 4. The final policy's MJX Push-T evaluation from step 2: all episodes in one compiled rollout, reward curves
    #    saved beside the results.
    mjx_dir = workdir / f"eval_{final}_pusht_mjx"
    mjx_result = json.loads((mjx_dir / "results.json").read_text())
    curves = np.load(mjx_dir / "rewards.npz")["reward"]
    assert curves.shape == (2, 16)
    np.testing.assert_allclose(mjx_result["episode_max_reward"], curves.max(axis=1), rtol=1e-6)


def _one_line_error(r) -> str:
    assert r.returncode != 0
    lines = [l for l in r.stderr.strip().splitlines() if not l.startswith(("I1", "W1"))]
    assert len(lines) == 1, r.stderr[-2000:]
    return lines[0]


def test_missing_dataset_is_one_line_naming_path_and_source(tmp_path):
    missing = tmp_path / "nope.zarr"
    line = _one_line_error(_run(_train_cmd(tmp_path / "run", f"--config.dataset.path={missing}")))
    assert str(missing) in line and "pusht.zip" in line


def test_dataset_without_episode_ends_is_one_line(tmp_path):
    import zarr

    bad = tmp_path / "bad.zarr"
    zarr.open_group(str(bad), mode="w", zarr_format=2).create_group("data")
    line = _one_line_error(_run(_train_cmd(tmp_path / "run", f"--config.dataset.path={bad}")))
    assert str(bad) in line and "meta/episode_ends" in line


def test_unknown_eval_env_is_one_line_before_training(tmp_path):
    line = _one_line_error(
        _run(_train_cmd(tmp_path / "run", "--config.eval.at_end=true", "--config.eval.envs=('lift_mjx',)"))
    )
    assert "config.eval.envs" in line and "'lift_mjx'" in line and "'pusht'" in line
    assert not (tmp_path / "run" / "checkpoints").exists(), "nothing may be trained or saved"


def test_unknown_config_key_is_an_error_naming_it(tmp_path):
    r = _run(_train_cmd(tmp_path / "run", "--config.train.nmu_steps=3"))
    assert r.returncode != 0 and "nmu_steps" in r.stderr


def test_compilation_cache_folder_and_override(monkeypatch, tmp_path):
    import jax

    from dp_jax import cli

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        cli.use_compilation_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "dp_jax" / "xla")
        jax.config.update("jax_compilation_cache_dir", before)
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "")  # the user's choice (here: no cache) is kept
        cli.use_compilation_cache()
        assert jax.config.jax_compilation_cache_dir == before
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def _keys(d, prefix=""):
    """The dotted names of every leaf of a (nested) ConfigDict."""
    keys = set()
    for name, value in d.items():
        keys |= _keys(value, f"{prefix}{name}.") if hasattr(value, "items") else {prefix + name}
    return keys


def test_every_task_config_has_the_shared_keys():
    """The blocks of dp_jax.config_blocks carry the same keys in every task's configs, so an override such as
    --config.train.num_devices=4 works for each (the robomimic configs once lacked train.num_devices)."""
    from configs import can, lift, square

    shared = ("policy", "diffusion", "optim", "ema", "train")
    reference = {block: _keys(pusht.get_config("keypoint")[block]) for block in shared}
    assert {"unet.conv_impl", "transformer.p_drop_attn"} <= reference["policy"]
    assert {"num_devices", "shard_params", "time_limit_s"} <= reference["train"]
    eval_keys = _keys(pusht.get_config("keypoint").eval)
    for module in (pusht, lift, square, can):
        for variant in module.VARIANTS:
            config = module.get_config(variant)
            for block in shared:
                assert _keys(config[block]) == reference[block], (module.__name__, variant, block)
            assert eval_keys <= _keys(config.eval), (module.__name__, variant)
