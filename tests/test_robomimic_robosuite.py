"""robosuite evaluation of a robomimic-task policy. The episode test (marker ``robosuite``) needs the robosuite
interpreter: ``python -m envs.robosuite_setup`` (the README's test command runs it first) or
$DP_JAX_ROBOSUITE_PYTHON."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from dp_jax import checkpoint, evaluate, normalizer, robomimic_config, training
from dp_jax.policy import DiffusionPolicy
from envs.robosuite_setup import has_robosuite, robosuite_python, worker_env

PYTHON = robosuite_python()


@pytest.fixture(scope="module")
def robosuite_interpreter():
    assert has_robosuite(PYTHON), (
        f"no robosuite in {PYTHON}: run python -m envs.robosuite_setup (or set DP_JAX_ROBOSUITE_PYTHON)"
    )


class ScriptedWorker:
    """Stands in for envs.robosuite_eval.Worker: each reply comes from ``make()`` after a ("make", spec, seed)
    request (which sets ``seed`` and zeroes ``steps``) or from ``step(actions)``; subclasses script them."""

    def __init__(self, python=None):
        self.seed, self.steps = None, 0

    def send(self, *request):
        self.request = request

    def receive(self):
        kind, *args = self.request
        if kind == "make":
            self.seed, self.steps = args[1], 0
            return self.make()
        return self.step(args[0])

    def close(self):
        pass


def _untrained_policy(config, shapes: dict):
    rng = np.random.default_rng(0)
    stats = {k: normalizer.fit_limits(rng.normal(size=(50, d))) for k, d in shapes.items()}
    stats["action"] = normalizer.fit_limits(rng.uniform(-1, 1, (50, 10)), identity_dims=range(3, 10))
    policy = DiffusionPolicy.from_config(config, stats, action_dim=10)
    example = {k: np.zeros((1, config.n_obs_steps, d), np.float32) for k, d in shapes.items()}
    state = training.create_train_state(policy, training.make_optimizer(config), jax.random.PRNGKey(0), example)
    return policy, state, stats


@pytest.mark.robosuite
@pytest.mark.usefixtures("robosuite_interpreter")
def test_robosuite_lowdim_episode_and_evaluate_command(tmp_path):
    config = robomimic_config.make_config("square", "smoke")
    shapes = {"object": 14, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
    _, state, stats = _untrained_policy(config, shapes)
    ckpt = checkpoint.Checkpointer(tmp_path / "run")
    meta = {
        "stats": normalizer.stats_to_json(stats),
        "obs_shapes": {k: [d] for k, d in shapes.items()},
        "obs_dtypes": {k: "float32" for k in shapes},
        "action_dim": 10,
    }
    ckpt.save(1, state, json.loads(config.to_json_best_effort()), meta)
    ckpt.close()
    # One short episode through the evaluation command, with a rollout video (offscreen rendering).
    env = dict(os.environ, DP_JAX_ROBOSUITE_PYTHON=PYTHON)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "dp_jax.evaluate",
            f"--workdir={tmp_path / 'run'}",
            "--num_episodes=1",
            "--workers=1",
        ],
        check=False,
        capture_output=True,
        text=True,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads((tmp_path / "run" / "eval_1" / "results.json").read_text())
    assert result["env"] == "robosuite" and result["n_episodes"] == 1 and result["seeds"] == [100_000]
    assert result["n_workers"] == 1 and result["first_call_drift"] == 0.0
    assert result["episode_steps"] == [config.eval.max_steps] and result["success_rate"] == 0.0
    # Square's staged rewards (robosuite's NutAssembly.staged_rewards): reach in (0, 0.1], grasp 0 or 0.35.
    assert result["stage_names"] == ["reach", "grasp", "lift", "hover"]
    [(reach, grasp, lift, hover)] = result["episode_stage_max"]
    assert 0.0 < reach <= 0.1 and grasp in (0.0, 0.35) and 0.0 <= lift <= 0.5 and 0.0 <= hover <= 0.7
    assert result["failed_stage_max_mean"] == result["episode_stage_max"][0]
    assert (tmp_path / "run" / "eval_1" / "rollouts.mp4").stat().st_size > 0


@pytest.mark.skipif(has_robosuite(sys.executable), reason="this interpreter has robosuite")
def test_worker_without_robosuite_fails_in_one_line(tmp_path):
    """An interpreter without robosuite (this venv has none) -> one line naming the interpreter and the cause."""
    from envs import robosuite_eval

    config = robomimic_config.make_config("square", "smoke")
    assert evaluate.resolve_env(config, None) == "robosuite"
    python = str(tmp_path / "bin" / "python")
    (tmp_path / "bin").mkdir()
    os.symlink(sys.executable, python)
    worker = robosuite_eval.Worker(python)
    worker.send("make", {"env_name": "NutAssemblySquare"}, 0)
    with pytest.raises(robosuite_eval.WorkerError) as err:
        worker.receive()
    worker.close()
    msg = str(err.value)
    assert "\n" not in msg and python in msg and "robosuite" in msg


@pytest.mark.skipif(has_robosuite(sys.executable), reason="this interpreter has robosuite")
def test_training_checks_the_robosuite_worker_before_its_first_step(tmp_path):
    """A run whose periodic evaluation could not start fails before training, not at its first evaluation."""
    from dp_jax import train
    from envs import robosuite_eval
    from tests.test_robomimic import write_robomimic

    config = robomimic_config.make_config("square", "smoke")
    config.dataset.path = str(tmp_path / "low_dim_abs.hdf5")
    write_robomimic(tmp_path / "low_dim_abs.hdf5")
    config.eval.every_steps = 5
    config.eval.robosuite.python = sys.executable  # no robosuite in this venv
    with pytest.raises(robosuite_eval.WorkerError) as err:
        train.train_and_evaluate(config, tmp_path / "run")
    msg = str(err.value)
    assert "\n" not in msg and sys.executable in msg and "robosuite" in msg
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_evaluation_gives_a_finished_workers_slot_to_the_next_seed(monkeypatch, capsys):
    """evaluate_robosuite with stand-in workers: an episode of seed s lasts 8 * (s % 5 + 1) steps and succeeds for
    even s, else runs to max_steps; results come back in seed order, and a worker whose episode ends starts the next
    seed at once, so the policy is called fewer times than rounds of n_workers episodes would need. The progress
    bar counts the successes."""
    from envs import robosuite_eval

    class FakeWorker(ScriptedWorker):
        def make(self):
            return {"obs": {"robot0_eef_pos": np.full(3, self.seed, np.float32)}, "frame": None, "rerendered": 0}

        def step(self, actions):
            self.steps += len(actions)
            done = self.seed % 2 == 0 and self.steps >= 8 * (self.seed % 5 + 1)
            obs = {"robot0_eef_pos": np.full(3, self.seed, np.float32)}
            # staged rewards that peak (seed / 10) in the second chunk and fall after it
            peak = self.seed / 10 if self.steps == 16 else self.seed / 100
            stages = [peak, 0.35 * (self.steps == 16), 0.0, 0.0]
            return {"obs": [obs] * len(actions), "frames": [], "success": done, "stages": stages, "rerendered": 0}

    calls = []

    def policy_fn(obs):
        batch = obs["robot0_eef_pos"]
        assert batch.shape[1:] == (2, 3) and len(batch) <= 3
        calls.append(sorted(batch[:, 0, 0].astype(int).tolist()))
        return np.zeros((len(batch), 8, 10))

    monkeypatch.setattr(robosuite_eval, "Worker", FakeWorker)
    seeds = list(range(10))
    result = robosuite_eval.evaluate_robosuite(
        policy_fn, seeds, {}, ("robot0_eef_pos",), 2, 8, 40, lambda a: a[..., :7], n_workers=3, progress=True
    )
    last_bar = capsys.readouterr().err.split("\r")[-1]
    assert "10/10" in last_bar and "success=5/10" in last_bar, last_bar
    lengths = [8 * (s % 5 + 1) if s % 2 == 0 else 40 for s in seeds]
    assert result["episode_success"] == [s % 2 == 0 for s in seeds] and result["episode_steps"] == lengths
    # Per episode the largest staged rewards over its chunks; seed 0's only chunk is its first (8 steps).
    expected = [[s / 10, 0.35, 0.0, 0.0] if lengths[s] >= 16 else [s / 100, 0.0, 0.0, 0.0] for s in seeds]
    np.testing.assert_allclose(result["episode_stage_max"], expected)
    failed = [expected[s] for s in seeds if s % 2]
    np.testing.assert_allclose(result["failed_stage_max_mean"], np.mean(failed, axis=0), atol=1e-4)
    assert result["stage_names"] == ["stage_0", "stage_1", "stage_2", "stage_3"]  # the spec names no env
    rounds = sum(max(lengths[r : r + 3]) // 8 for r in range(0, 10, 3))  # policy calls of 3-episode rounds
    assert len(calls) < rounds and sum(map(len, calls)) == sum(lengths) // 8


def test_worker_renders_noise_frames_again(monkeypatch):
    """The worker's observation: a noise camera frame is replaced by a fresh rendering of that camera (only that
    camera's) and counted; a frame that stays noise is given up after RERENDER_TRIES renderings; clean frames and
    low-dim envs cost no rendering."""
    from envs import robosuite_worker

    scene = np.broadcast_to(np.arange(84, dtype=np.uint8)[None, :, None], (84, 84, 3))  # roughness 1
    noise = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    spec = {"camera_names": ["agentview", "robot0_eye_in_hand"], "image_size": 84}
    renders = []  # the frames successive renderings of the agentview camera return

    def render_camera(env, camera, size):
        assert camera == "agentview" and size == 84
        return renders.pop(0)

    monkeypatch.setattr(robosuite_worker, "render_camera", render_camera)
    raw = {"agentview_image": noise, "robot0_eye_in_hand_image": scene, "robot0_eef_pos": np.zeros(3)}
    obs, n = robosuite_worker.observation(None, dict(raw, agentview_image=scene), spec)
    assert n == 0
    renders[:] = [noise, scene]  # the first rendering again is noise too, the second a scene
    obs, n = robosuite_worker.observation(None, raw, spec)
    assert n == 2 and not renders
    np.testing.assert_array_equal(obs["agentview_image"], scene)
    np.testing.assert_array_equal(obs["robot0_eye_in_hand_image"], scene)  # never rendered: the stub asserts so
    renders[:] = [noise] * robosuite_worker.RERENDER_TRIES
    obs, n = robosuite_worker.observation(None, raw, spec)
    assert n == robosuite_worker.RERENDER_TRIES and not renders
    np.testing.assert_array_equal(obs["agentview_image"], noise)
    assert robosuite_worker.observation(None, {"robot0_eef_pos": np.zeros(3)}, {"camera_names": []})[1] == 0


@pytest.mark.render
def test_render_camera_gives_the_camera_observation(tmp_path):
    """render_camera (the worker's rendering again) against robosuite's own camera observations, at the reset and
    after steps that move the arm: the same pixels, and the observations after it unchanged (it leaves the
    observables' sampling alone). Needs OpenGL; runs under the robosuite interpreter."""
    script = tmp_path / "check.py"
    script.write_text(
        """
import numpy as np
from envs.robosuite_worker import make_env, render_camera
spec = {"env_name": "NutAssemblySquare", "robots": ["Panda"], "camera_names": ["agentview", "robot0_eye_in_hand"],
        "image_size": 84, "control_freq": 20}
def episode(render):
    env = make_env(spec, 100000)
    obs, seen = env.reset(), []
    action = np.r_[obs["robot0_eef_pos"] + [0.05, 0, 0], np.pi, 0, 0, -1.0]
    for _ in range(4):
        for camera in spec["camera_names"] if render else ():
            assert np.array_equal(render_camera(env, camera, 84), obs[camera + "_image"]), camera
        seen.append({k: np.array(v) for k, v in obs.items()})
        obs = env.step(action)[0]
    env.close()
    return seen
for plain, rendered in zip(episode(False), episode(True)):
    assert all(np.array_equal(plain[k], rendered[k]) for k in plain)
print("same")
"""
    )
    run = subprocess.run([PYTHON, str(script)], check=False, capture_output=True, text=True, env=worker_env())
    assert run.stdout.strip().endswith("same"), run.stderr[-2000:]


def test_roughness_of_known_images():
    """Mean |difference| of horizontally adjacent pixels, against images whose value is known by construction."""
    from envs.robosuite_worker import NOISE_LEVELS, roughness

    ramp = np.broadcast_to((3 * np.arange(84, dtype=np.uint8))[None, :, None], (84, 84, 3))  # +3 per column
    stripes = np.broadcast_to((255 * (np.arange(84) % 2)).astype(np.uint8)[None, :, None], (84, 84, 3))
    np.testing.assert_allclose(
        roughness(np.stack([np.full((84, 84, 3), 7, np.uint8), ramp, stripes])), [0, 3, 255]
    )
    # Uniform noise: E|U - V| for independent uniform integers 0..255 is (256**2 - 1) / (3 * 256) = 85.3; over
    # 84 * 83 * 3 differences (std ~60 each, neighbours correlated) the mean is within ~3 levels of it.
    noise = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    assert abs(float(roughness(noise)) - (256**2 - 1) / (3 * 256)) < 3.0 and roughness(noise) > NOISE_LEVELS


def test_evaluation_counts_noise_frames(monkeypatch, capsys):
    """evaluate_robosuite with stand-in workers whose camera frames are noise on seed 1's second and third steps (and
    that say they rendered 5 frames again in seed 2's episode): the summary counts both, names the noisy episode, and a
    warning says so."""
    from envs import robosuite_eval

    scene = np.broadcast_to(np.arange(84, dtype=np.uint8)[None, :, None], (84, 84, 3))  # roughness 1
    noise = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)

    class FakeWorker(ScriptedWorker):
        def obs(self):
            bad = self.seed == 1 and self.steps in (2, 3)
            return {"agentview_image": noise if bad else scene, "robot0_eef_pos": np.zeros(3, np.float32)}

        def make(self):
            return {"obs": self.obs(), "frame": None, "rerendered": 0}

        def step(self, actions):
            obs = []
            for _ in actions:
                self.steps += 1
                obs.append(self.obs())
            again = 5 if self.seed == 2 and self.steps == 4 else 0
            return {"obs": obs, "frames": [], "success": False, "stages": None, "rerendered": again}

    monkeypatch.setattr(robosuite_eval, "Worker", FakeWorker)
    result = robosuite_eval.evaluate_robosuite(
        lambda obs: np.zeros((len(obs["robot0_eef_pos"]), 4, 7)),
        [0, 1, 2],
        {},
        ("agentview_image", "robot0_eef_pos"),
        2,
        4,
        8,
        lambda a: a,
        n_workers=2,
        noise_reruns=0,
    )
    assert result["noisy_frames"] == 2 and result["noisy_episodes"] == [1] and result["rerendered_frames"] == 5
    assert result["noise_reruns"] == 0 and result["rerun_episodes"] == []
    assert "warning: 2 camera frames in 1 episodes (first: episode 1) were noise" in capsys.readouterr().err


def test_evaluation_runs_noisy_episodes_again(monkeypatch, capsys):
    """evaluate_robosuite with stand-in workers: seed 1's first run and every run of seed 3 give a noise frame at
    step 2, and a run succeeds at step 4 unless it saw noise. A noisy run is abandoned after its chunk and its
    episode made again after the queued ones, at most noise_reruns=2 times; the score, the staged rewards' episode and
    the video come from the run that counts, and only seed 3's last run is left as noise."""
    from envs import pusht_reference, robosuite_eval

    scene = np.broadcast_to(np.arange(84, dtype=np.uint8)[None, :, None], (84, 84, 3))
    noise = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    made = []  # seeds in the order their envs were made

    class FakeWorker(ScriptedWorker):
        def make(self):
            made.append(self.seed)
            self.run = made.count(self.seed)
            return {"obs": self.obs(), "frame": np.full((2, 2, 3), self.run, np.uint8), "rerendered": 0}

        def obs(self):
            bad = self.steps == 2 and (self.seed == 3 or (self.seed == 1 and self.run == 1))
            return {"agentview_image": noise if bad else scene, "robot0_eef_pos": np.zeros(3, np.float32)}

        def step(self, actions):
            obs = []
            for _ in actions:
                self.steps += 1
                obs.append(self.obs())
            clean = not (self.seed == 3 or (self.seed == 1 and self.run == 1))
            frames = [np.full((2, 2, 3), self.run, np.uint8)] * len(actions)
            return {
                "obs": obs,
                "frames": frames,
                "success": clean and self.steps >= 4,
                "stages": None,
                "rerendered": 0,
            }

    videos = []
    monkeypatch.setattr(robosuite_eval, "Worker", FakeWorker)
    monkeypatch.setattr(pusht_reference, "write_video", lambda frames, path, fps: videos.append(frames))
    result = robosuite_eval.evaluate_robosuite(
        lambda obs: np.zeros((len(obs["robot0_eef_pos"]), 4, 7)),
        [0, 1, 2, 3],
        {},
        ("agentview_image", "robot0_eef_pos"),
        2,
        4,
        8,
        lambda a: a,
        n_workers=2,
        video_path="unused.mp4",
        video_episodes=2,
    )
    assert made == [0, 1, 2, 3, 1, 3, 3]
    assert result["episode_success"] == [True, True, True, False] and result["episode_steps"] == [4, 4, 4, 8]
    assert result["noise_reruns"] == 3 and result["rerun_episodes"] == [1, 3]
    assert result["noisy_frames"] == 1 and result["noisy_episodes"] == [3]
    # episode 0's run (make + 4 steps), then episode 1's second run only
    assert [int(f[0, 0, 0]) for f in videos[0]] == [1] * 5 + [2] * 5
    assert "warning: 1 camera frames in 1 episodes (first: episode 3) were noise" in capsys.readouterr().err


def test_check_images_flags_noise_frames_and_rejects_other_files(tmp_path):
    """tools/check_images.py on files the test writes: the noise frame is found (demo, step), the exit code is 1, a
    clean file exits 0, and a file that is not a robomimic image dataset gets one line naming it."""
    import h5py

    clean, noisy, lowdim = tmp_path / "clean.hdf5", tmp_path / "noisy.hdf5", tmp_path / "lowdim.hdf5"
    scene = np.broadcast_to(np.arange(84, dtype=np.uint8)[None, :, None], (5, 84, 84, 3)).copy()
    for path, bad in ((clean, None), (noisy, ("demo_10", 3))):
        with h5py.File(path, "w") as f:
            for demo in ("demo_2", "demo_10"):
                frames = scene.copy()
                if bad and demo == bad[0]:
                    frames[bad[1]] = np.random.default_rng(0).integers(0, 256, (84, 84, 3))
                f[f"data/{demo}/obs/agentview_image"] = frames
                f[f"data/{demo}/obs/robot0_eef_pos"] = np.zeros((5, 3), np.float32)
    with h5py.File(lowdim, "w") as f:
        f["data/demo_0/obs/robot0_eef_pos"] = np.zeros((5, 3), np.float32)

    def run(*args):
        return subprocess.run(
            [sys.executable, "tools/check_images.py", *map(str, args)], check=False, capture_output=True, text=True
        )

    assert run(clean).returncode == 0
    flagged = run(noisy, "--out", tmp_path / "report.json")
    assert flagged.returncode == 1 and "1 of 10 frames flagged, in 1 demos" in flagged.stdout
    report = json.loads((tmp_path / "report.json").read_text())["cameras"]["agentview_image"]
    assert report["first"][0][:2] == ["demo_10", 3] and report["first"][0][2] > 80
    rejected = run(lowdim)
    assert rejected.returncode == 1 and rejected.stderr.strip().count("\n") == 0
    assert "lowdim.hdf5: no camera observations" in rejected.stderr
