"""Scripted experts with privileged object state in robosuite, writing robomimic-format hdf5 demonstrations.

  python -m envs.robosuite_expert --task=square --n=200 --out=data/robomimic/square/scripted/image_abs.hdf5

Runs under an interpreter with robosuite 1.5 (``tools/make_demos.py --task=lift|square`` starts it under
$DP_JAX_ROBOSUITE_PYTHON). Needs only numpy, h5py, tqdm and robosuite.

Experts (legs of world-frame goals from privileged object poses, reached by moving an absolute OSC pose target
at a per-episode speed; gripper -1 open, +1 closed):
  lift    above the cube (6..12 cm), down, close, lift to 15..22 cm above it.
  square  above the nut's handle (7..12 cm; yaw set so the fingers close across the handle), down, close, lift
          14..20 cm while turning the handle toward the robot, then steer the NUT's centre (live nut-from-eef
          offset, as the nut slips in the grip) over the square peg to 3 mm, lower it to 3 cm above the table,
          release, retreat 5..10 cm up.
Variation: robosuite's random object placement per seed, plus per-episode waypoint offsets (up to 4 mm) and
heights, speed (0.6..1.4 cm and 0.04..0.08 rad per control step), holds (pauses of 0..18 steps) and Gaussian
noise (std 0.5..2 mm) on the commanded position. An episode counts as a success when robosuite's success check
holds at its last step.

File layout (robomimic): ``data/demo_i/{actions, actions_delta, states, rewards, dones, obs/<key>}`` with
``actions`` absolute (pos 3 m + axis-angle 3 rad, world frame, + gripper; as Diffusion Policy's *_abs.hdf5) and
``actions_delta`` the same command in robosuite's delta OSC units ((target - current) / (0.05 m, 0.5 rad),
clipped to [-1, 1]); ``states`` the flattened MuJoCo state before each action; ``obs`` keys object,
robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, and with --images agentview_image and
robot0_eye_in_hand_image (84x84 uint8, as robosuite renders them, i.e. as envs/robosuite_eval.py feeds a policy);
attributes ``model_file`` and ``seed`` per demo; ``data`` attributes env_args (JSON), total, expert_success_rate,
n_failed, n_attempts; ``mask/train`` and ``mask/valid`` (every 10th demo from the last). Only successful episodes
are kept; ``<out>.json`` beside the file summarizes the run. Written to a temporary file and renamed into place.

``--images_from=LOWDIM.hdf5`` adds the two camera views to episodes this module recorded without them: each
recorded state is loaded into the episode's model and rendered (as robomimic converts states to observations), and
everything else is copied. The simulation, most of the cost, can then run on any CPU and only the rendering where
there is a GPU. A live step renders the scene of the state one physics step (2 ms) before the recorded one (MuJoCo's
step leaves the kinematics of its start), so the two differ by sub-pixel motion (tests/test_robosuite_expert.py
measures it).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import multiprocessing
import os
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import NamedTuple

import numpy as np

TASKS = {"lift": "Lift", "square": "NutAssemblySquare"}
CONTROL_HZ = 20
LOWDIM_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
STEP_KEYS = ("actions", "actions_delta", "states", "rewards")  # per-step datasets at a demo's top level


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="robosuite task")
    p.add_argument("--n", type=int, default=200, help="successful episodes to keep (default: 200)")
    p.add_argument("--out", required=True, help="output .hdf5 path")
    p.add_argument("--seed", type=int, default=0, help="first episode seed (episode i uses seed + i)")
    p.add_argument("--max_steps", type=int, default=400, help="control steps per episode (20 Hz; default 400)")
    p.add_argument("--images", action="store_true", help="record 84x84 agentview and eye-in-hand images")
    p.add_argument("--images_from", default=None, help="render the images of this file's episodes (see above)")
    p.add_argument("--max_attempts", type=int, default=None, help="give up after this many (default: 2 n)")
    p.add_argument("--workers", type=int, default=1, help="episodes simulated in parallel processes (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument(
        "--compression",
        choices=("gzip", "none"),
        default="gzip",
        help="hdf5 compression of every dataset (default gzip; none writes and reads faster, ~4x larger with images)",
    )
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error(f"--workers={args.workers}: must be at least 1")
    return args


def axis_angle(m: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (3,) rotation vector (rad), angle in [0, pi]."""
    cos = np.clip((np.trace(m) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-7:
        return np.zeros(3)
    if angle > np.pi - 1e-4:  # axis from the symmetric part: R = 2 a a^T - I
        a = np.sqrt(np.maximum((np.diag(m) + 1) / 2, 0))
        i = int(np.argmax(a))
        a = (m[:, i] + m[i, :]) / (4 * a[i]) if a[i] > 0 else a
        a[i] = np.sqrt(max((m[i, i] + 1) / 2, 0))
        return a / np.linalg.norm(a) * angle
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return w / (2 * np.sin(angle)) * angle


def rotation(rotvec: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (rad) -> (3, 3) rotation matrix (Rodrigues)."""
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return np.eye(3)
    k = np.cross(np.eye(3), rotvec / angle)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grasp_rotation(eef_mat: np.ndarray, closing_axis_world: np.ndarray, across: np.ndarray) -> np.ndarray:
    """The eef rotation pointing straight down whose finger-closing axis lies along ``across`` (world xy).

    eef_mat: current (3, 3) world-from-eef; closing_axis_world: current direction the fingers close along."""
    z = eef_mat[:, 2]
    down = np.eye(3)
    # Rotate the current frame so its approach axis points down (minimal rotation), then yaw to align.
    v = np.cross(z, [0.0, 0.0, -1.0])
    s, c = np.linalg.norm(v), np.dot(z, [0.0, 0.0, -1.0])
    if s > 1e-9:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
        down = np.eye(3) + s * k + (1 - c) * k @ k
    closing = down @ closing_axis_world
    yaw = np.arctan2(across[1], across[0]) - np.arctan2(closing[1], closing[0])
    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2  # the gripper is symmetric: turn by at most 90 degrees
    return rot_z(yaw) @ down @ eef_mat


class Leg(NamedTuple):
    """One expert leg: move the controlled point (``frame="eef"``) or the held nut's centre (``frame="nut"``,
    converted to an eef goal with the live nut-from-eef offset every step) to ``goal`` (3, m, world), or the
    controlled point by ``goal`` from where it was when the leg began (``frame="start"``), with the
    eef at ``rot`` (3, 3) and gripper ``grip`` (-1 open, +1 closed); the leg ends once that point is within
    ``tol`` (m) of the goal (or ``MAX_LEG_STEPS`` control steps after the leg began), then holds ``hold`` steps."""

    goal: np.ndarray
    rot: np.ndarray
    grip: float
    hold: int
    frame: str = "eef"
    tol: float = 0.01


MAX_LEG_STEPS = 80


def plan(task: str, p: dict, closing_axis: np.ndarray, rng) -> list[Leg]:
    """The task's legs from privileged state ``p`` (see envs/robosuite_worker.py ``privileged``); ``rng`` draws
    the per-episode waypoint offsets (m) and holds (control steps)."""
    jitter = lambda scale=0.004: rng.uniform(-scale, scale, 3)
    hold = lambda lo, hi: int(rng.integers(lo, hi + 1))
    if task == "lift":
        cube = p["cube_pos"]
        rot = grasp_rotation(p["eef_mat"], closing_axis, p["cube_mat"][:, 1])
        grasp = cube + [0, 0, -0.005]
        return [
            Leg(cube + [0, 0, rng.uniform(0.06, 0.12)] + jitter(), rot, -1.0, hold(0, 3)),
            Leg(grasp + jitter(0.003), rot, -1.0, hold(0, 4)),
            Leg(grasp, rot, 1.0, hold(8, 12), tol=0.03),
            Leg(cube + [0, 0, rng.uniform(0.15, 0.22)] + jitter(), rot, 1.0, hold(3, 8)),
        ]
    handle, nut, peg = p["SquareNut_handle_pos"], p["SquareNut_pos"], p["square_peg_pos"]
    handle_dir = (handle - nut)[:2] / np.linalg.norm((handle - nut)[:2])
    rot = grasp_rotation(p["eef_mat"], closing_axis, np.array([-handle_dir[1], handle_dir[0], 0.0]))
    grasp = handle.copy()  # the fingertips touch the table a few mm lower
    table_z = nut[2]  # the nut rests on the table at reset
    # The Panda cannot reach past the peg with the handle pointing away from it (+x): turn the handle's direction
    # into [100, 260] degrees (any yaw of the nut fits the peg); the nut turns about the grasp with the eef.
    angle = np.arctan2(handle_dir[1], handle_dir[0]) % (2 * np.pi)
    wanted = np.clip(angle, np.radians(100) + rng.uniform(0, 0.3), np.radians(260) - rng.uniform(0, 0.3))
    carry = rot_z(wanted - angle) @ rot
    return [
        Leg(handle + [0, 0, rng.uniform(0.07, 0.12)] + jitter(), rot, -1.0, hold(0, 3)),
        Leg(grasp + jitter() * [1, 1, 0.5], rot, -1.0, hold(1, 4), tol=0.006),
        Leg(grasp, rot, 1.0, hold(14, 18), tol=0.03),
        Leg(grasp + [0, 0, rng.uniform(0.14, 0.2)], carry, 1.0, hold(0, 3)),
        # From here on the NUT centre is steered: it slips and turns in the grip while carried.
        Leg(np.r_[peg[:2], table_z + rng.uniform(0.17, 0.22)], carry, 1.0, hold(2, 6), "nut", 0.003),
        Leg(np.r_[peg[:2], table_z + 0.03], carry, 1.0, hold(1, 4), "nut", 0.005),
        Leg(np.r_[peg[:2], table_z + 0.03], carry, -1.0, hold(6, 10), "nut", 1.0),
        Leg(np.r_[0, 0, rng.uniform(0.05, 0.1)], carry, -1.0, hold(0, 4), "start"),
    ]


def closing_axis_world(env) -> np.ndarray:
    """Unit world direction between the two fingers (the axis they close along)."""
    sim = env.sim
    left = sim.data.body_xpos[sim.model.body_name2id("gripper0_right_leftfinger")]
    right = sim.data.body_xpos[sim.model.body_name2id("gripper0_right_rightfinger")]
    d = left - right
    return d / np.linalg.norm(d)


def run_episode(env, task: str, seed: int, max_steps: int, spec: dict):
    """One scripted episode from the env's reset state -> (success at the last step, {key: (T, ...) array}); the
    images too if ``spec`` (the env's) names cameras, a frame that is noise rendered again as the evaluation's
    workers do (envs/robosuite_worker.py)."""
    from envs.robosuite_worker import observation, privileged

    images = bool(spec["camera_names"])
    rng = np.random.default_rng(seed)
    obs = observation(env, env.reset(), spec)[0]
    first = privileged(env)
    axis = closing_axis_world(env)
    plan_seed = int(rng.integers(2**31))
    legs = plan(task, first, axis, np.random.default_rng(plan_seed))
    speed = rng.uniform(0.006, 0.014)  # m per control step
    turn_speed = rng.uniform(0.04, 0.08)  # rad per control step
    target_rot = first["eef_mat"]
    noise = rng.uniform(0.0005, 0.002)  # m, std of the commanded position's Gaussian noise
    target = first["eef_pos"].copy()
    keys = ("object-state",) + LOWDIM_KEYS + (IMAGE_KEYS if images else ())
    rec = {k: [] for k in keys + STEP_KEYS}
    leg, held, leg_steps = 0, 0, 0
    state = first
    while len(rec["actions"]) < max_steps and leg < len(legs):
        if leg < 2:  # the objects settle after the reset: track them until the grasp (same offsets and rotation)
            legs = plan(task, dict(state, eef_mat=first["eef_mat"]), axis, np.random.default_rng(plan_seed))
        g = legs[leg]
        if leg_steps == 0:
            start = state["eef_pos"]
        offset = {"eef": 0.0, "start": start}.get(g.frame, state["eef_pos"] - state.get("SquareNut_pos", 0.0))
        goal = g.goal + offset
        delta = goal - target
        dist = np.linalg.norm(delta)
        target = goal.copy() if dist <= speed else target + delta / dist * speed
        turn = axis_angle(g.rot @ target_rot.T)
        angle = np.linalg.norm(turn)
        target_rot = g.rot if angle <= turn_speed else rotation(turn / angle * turn_speed) @ target_rot
        command = target + rng.normal(scale=noise, size=3)
        action = np.r_[command, axis_angle(target_rot), g.grip]
        rot_err = axis_angle(target_rot @ state["eef_mat"].T)
        pos_err = command - state["eef_pos"]
        action_delta = np.r_[np.clip(pos_err / 0.05, -1, 1), np.clip(rot_err / 0.5, -1, 1), g.grip]
        for k in keys:
            rec[k].append(np.asarray(obs[k]))
        rec["states"].append(env.sim.get_state().flatten())
        raw, reward, _, _ = env.step(action)
        obs = observation(env, raw, spec)[0]
        rec["actions"].append(action)
        rec["actions_delta"].append(action_delta)
        rec["rewards"].append(reward)
        state = privileged(env)
        leg_steps += 1
        point = (
            state["SquareNut_pos"] if g.frame == "nut" else state["eef_pos"] - (start if g.frame == "start" else 0)
        )
        if g.frame == "nut" and g.grip > 0 and point[2] < env.table_offset[2] + 0.02:  # resting: 1 cm above
            break  # the nut fell out of the grip: a failed episode
        if np.linalg.norm(g.goal - point) < g.tol or leg_steps > MAX_LEG_STEPS:
            held += 1
            if held > g.hold:
                leg, held, leg_steps = leg + 1, 0, 0
    return bool(env._check_success()), {k: np.stack(v) for k, v in rec.items()}


def noise_frames(path: Path, threshold: float | None = None) -> dict:
    """Camera frames of a robomimic-layout hdf5 file that are noise rather than a scene (mean adjacent-pixel
    difference above ``threshold``, default envs.robosuite_worker.NOISE_LEVELS) -> {camera key: {"frames",
    "flagged", "demos_flagged", "first": [[demo, step, roughness], ...] (<= 10)}}; ValueError (one line) for a file
    without ``data/demo_N`` groups or without camera observations (uint8 (T, H, W, C) arrays under
    data/<demo>/obs)."""
    import h5py

    from dp_jax.data.robomimic import demo_names
    from envs.robosuite_worker import NOISE_LEVELS, roughness

    threshold = NOISE_LEVELS if threshold is None else threshold
    report: dict = {}
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: no 'data' group (not a robomimic-layout dataset)")
        for demo in demo_names(f, path):
            obs = f["data"][demo].get("obs", {})
            for key in obs:
                if obs[key].ndim != 4 or obs[key].dtype != np.uint8:
                    continue  # not a camera
                r = roughness(obs[key][()])
                entry = report.setdefault(key, {"frames": 0, "flagged": 0, "demos_flagged": 0, "first": []})
                bad = np.flatnonzero(r > threshold)
                entry["frames"] += len(r)
                entry["flagged"] += len(bad)
                entry["demos_flagged"] += int(len(bad) > 0)
                for t in bad[: 10 - len(entry["first"])]:
                    entry["first"].append([demo, int(t), round(float(r[t]), 1)])
    if not report:
        raise ValueError(f"{path}: no camera observations (uint8 (T, H, W, C) arrays under data/<demo>/obs)")
    return report


def write_hdf5(
    path: Path, episodes: list, spec: dict, attempts: int, n_failed: int, compression: str | None = "gzip"
) -> None:
    """[(seed, model xml, {key: (T, ...) array})] -> robomimic layout (see the module docstring), written to a
    temporary file and renamed into place; compression: h5py's filter for every per-step dataset (None: none)."""
    import h5py

    tmp = path.with_name(f".{path.name}.tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total = 0
        for i, (seed, model_xml, ep) in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            n = len(ep["actions"])
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = model_xml
            g.attrs["seed"] = seed
            for k in STEP_KEYS:
                g.create_dataset(k, data=ep[k], compression=compression)
            g.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.int64))
            for k in ep:
                if k.startswith("robot0_") or k.endswith("_image") or k == "object-state":
                    name = "object" if k == "object-state" else k
                    g.create_dataset(f"obs/{name}", data=ep[k], compression=compression)
            total += n
        data.attrs["total"] = total
        env_kwargs = {k: v for k, v in spec.items() if k != "env_name"}
        data.attrs["env_args"] = json.dumps(
            {"env_name": spec["env_name"], "type": 1, "env_kwargs": dict(env_kwargs, control_delta=False)}
        )
        data.attrs["expert_success_rate"] = (attempts - n_failed) / attempts
        data.attrs["n_failed"] = n_failed
        data.attrs["n_attempts"] = attempts
        names = [f"demo_{i}" for i in range(len(episodes))]
        valid = set(names[::-10]) if len(names) > 1 else set()  # 10%, at least one of two or more demos
        f.create_dataset("mask/train", data=np.array([n for n in names if n not in valid], dtype="S"))
        f.create_dataset("mask/valid", data=np.array([n for n in names if n in valid], dtype="S"))
    os.replace(tmp, path)


def read_episodes(path: Path, env_name: str) -> tuple[list, dict]:
    """The episodes of a file this module wrote -> ([(seed, model xml, {key: (T, ...) array})], data attributes).
    Exits with a one-line error naming the file and what it lacks."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        sys.exit(f"--images_from={path}: cannot read it as hdf5 ({e})")
    with f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            sys.exit(f"--images_from={path}: no data group with env_args (not a robomimic file)")
        found = json.loads(f["data"].attrs["env_args"])["env_name"]
        if found != env_name:
            sys.exit(f"--images_from={path}: its episodes are {found}, not --task's {env_name}")
        episodes = []
        for name in sorted(f["data"], key=lambda n: int(n.removeprefix("demo_"))):
            g = f["data"][name]
            need = [*STEP_KEYS, "obs/object", *(f"obs/{k}" for k in LOWDIM_KEYS)]
            missing = [k for k in need if k not in g] + [a for a in ("model_file", "seed") if a not in g.attrs]
            if missing:
                sys.exit(f"--images_from={path}: data/{name} has no {missing[0]} (not written by this module)")
            ep = {k: g[k][()] for k in STEP_KEYS}
            ep["object-state"] = g["obs/object"][()]
            ep.update({k: g[f"obs/{k}"][()] for k in LOWDIM_KEYS})
            episodes.append((int(g.attrs["seed"]), str(g.attrs["model_file"]), ep))
        attrs = {k: int(f["data"].attrs[k]) for k in ("n_failed", "n_attempts")}
    return episodes, attrs


_RENDER_SCENE = {}  # per process: the env that renders, and the model xml it holds


def local_assets(model_xml: str) -> str:
    """``model_xml`` with its mesh and texture paths moved into this robosuite's ``models/assets`` (a recorded
    model names the files of the machine that recorded it)."""
    import robosuite

    assets = Path(robosuite.__file__).parent / "models" / "assets"
    return re.sub(r'file="[^"]*?/robosuite/models/assets/', f'file="{assets}/', model_xml)


def render_states(spec: dict, model_xml: str, states: np.ndarray) -> dict:
    """(T, S) flattened MuJoCo states in the scene ``model_xml`` -> {camera key: (T, H, W, 3) uint8} as the env's
    observations show them. One env per process, reloaded only when the model changes."""
    from envs.robosuite_worker import make_env

    if "env" not in _RENDER_SCENE:
        _RENDER_SCENE.update(env=make_env(spec, 0), xml=None)
    env, model_xml = _RENDER_SCENE["env"], local_assets(model_xml)
    if _RENDER_SCENE["xml"] != model_xml:
        try:
            env.reset_from_xml_string(model_xml)
        except ValueError as e:  # e.g. attributes a newer MuJoCo wrote ("colorspace" of 3.3.7 in 3.3.0)
            import mujoco

            raise ValueError(
                f"a recorded model does not load in MuJoCo {mujoco.__version__} ({' '.join(str(e).split())}); "
                "record and render with the same MuJoCo"
            ) from None
        _RENDER_SCENE["xml"] = model_xml
    env.sim.reset()
    frames = {k: [] for k in IMAGE_KEYS}
    for state in states:
        env.sim.set_state_from_flattened(state)
        env.sim.forward()
        obs = env._get_observations(force_update=True)
        for k in IMAGE_KEYS:
            frames[k].append(obs[k])
    return {k: np.stack(v) for k, v in frames.items()}


def render_episode(spec: dict, episode: tuple):
    """(seed, model xml, {key: array}) -> the same with the camera keys added."""
    seed, model_xml, ep = episode
    return seed, model_xml, dict(ep, **render_states(spec, model_xml, ep["states"]))


def simulate_seed(spec: dict, task: str, max_steps: int, seed: int):
    """One expert episode in a fresh env -> (seed, success, model xml, {key: (T, ...) array})."""
    from envs.robosuite_worker import make_env

    env = make_env(spec, seed)
    try:
        success, ep = run_episode(env, task, seed, max_steps, spec)
        return seed, success, env.sim.model.get_xml(), ep
    finally:
        env.close()


def simulate(spec: dict, args, run) -> tuple[list, int, int]:
    """The first ``args.n`` successful expert episodes in seed order, simulated with ``run`` (a map) ->
    ([(seed, model xml, {key: array})], episodes simulated, failures left out)."""
    from tqdm import tqdm

    max_attempts = args.max_attempts or 2 * args.n
    episodes, n_failed, attempts = [], 0, 0
    bar = tqdm(total=args.n, desc=f"{args.task} expert", unit="demo")
    job = functools.partial(simulate_seed, spec, args.task, args.max_steps)
    while len(episodes) < args.n and attempts < max_attempts:
        # A wave of seeds, in seed order; the wave is sized so that it rarely overshoots n by much.
        wave = min(max(args.workers, args.n - len(episodes)), max_attempts - attempts)
        for seed, success, model_xml, ep in run(job, range(args.seed + attempts, args.seed + attempts + wave)):
            attempts += 1
            if success and len(episodes) < args.n:
                episodes.append((seed, model_xml, ep))
                bar.update(1)
            elif not success:
                n_failed += 1
            bar.set_postfix(success=f"{(attempts - n_failed) / attempts:.0%}")
    bar.close()
    rate = (attempts - n_failed) / attempts
    print(f"expert success rate {rate:.1%} ({n_failed} failed of {attempts} episodes, left out)")
    if not episodes:
        sys.exit("no successful episodes: nothing written")
    if len(episodes) < args.n:
        print(f"warning: only {len(episodes)} successful episodes after {attempts} attempts", file=sys.stderr)
    return episodes, attempts, n_failed


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        sys.exit(f"{out} exists (pass --overwrite to replace it)")
    from tqdm import tqdm

    spec = {
        "env_name": TASKS[args.task],
        "robots": ["Panda"],
        "camera_names": [c.removesuffix("_image") for c in IMAGE_KEYS] if args.images or args.images_from else [],
        "image_size": 84,
        "control_freq": CONTROL_HZ,
    }
    start = time.time()
    with contextlib.ExitStack() as stack:
        if args.workers > 1:  # spawn: no EGL or MuJoCo state shared with the parent
            ctx = multiprocessing.get_context("spawn")
            run = stack.enter_context(ProcessPoolExecutor(args.workers, mp_context=ctx)).map
        else:
            run = map
        if args.images_from:
            recorded, attrs = read_episodes(Path(args.images_from), spec["env_name"])
            attempts, n_failed = attrs["n_attempts"], attrs["n_failed"]
            rendered = run(functools.partial(render_episode, spec), recorded)
            try:
                episodes = list(tqdm(rendered, total=len(recorded), desc=f"{args.task} images", unit="demo"))
            except ValueError as e:
                sys.exit(f"--images_from={args.images_from}: {e}")
        else:
            episodes, attempts, n_failed = simulate(spec, args, run)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_hdf5(out, episodes, spec, attempts, n_failed, None if args.compression == "none" else args.compression)
    lengths = [len(ep["actions"]) for _, _, ep in episodes]
    images = bool(spec["camera_names"])
    seeds = [seed for seed, _, _ in episodes]
    summary = {
        "task": args.task,
        "env_name": spec["env_name"],
        "n_episodes": len(episodes),
        "n_steps": int(sum(lengths)),
        "episode_length_mean": float(np.mean(lengths)),
        "episode_length_max": int(max(lengths)),
        "episodes_simulated": attempts,
        "expert_success_rate": (attempts - n_failed) / attempts,
        "failures_left_out": n_failed,
        "seeds": [min(seeds), max(seeds)] if args.images_from else [args.seed, args.seed + attempts - 1],
        "control_hz": CONTROL_HZ,
        "images": images,
        "images_from": args.images_from,
        # camera frames that are noise in the written file (noise_frames; tools/check_images.py lists them)
        "noisy_frames": sum(e["flagged"] for e in noise_frames(out).values()) if images else None,
        "action": "absolute OSC pose: pos (3, m, world) + axis-angle (3, rad, world) + gripper (1, -1 open .. +1"
        " closed); actions_delta: robosuite delta OSC input (pos / 0.05 m, axis-angle / 0.5 rad, clipped to 1)",
        "seconds": round(time.time() - start, 1),
    }
    if summary["noisy_frames"]:
        print(
            f"warning: {summary['noisy_frames']} camera frames in {out} are noise: python tools/check_images.py {out}",
            file=sys.stderr,
        )
    summary_path = out.with_suffix(".json")
    tmp = summary_path.with_name(f".{summary_path.name}.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, summary_path)
    print(f"wrote {len(episodes)} episodes / {sum(lengths)} steps to {out} and {summary_path}")
    return summary


if __name__ == "__main__":
    main()
