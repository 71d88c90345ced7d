"""One robosuite environment in its own process, driven over pipes: ``python -m envs.robosuite_worker``.

Needs only numpy and robosuite (no JAX), so it may run under another interpreter than dp_jax's (robosuite pins
numpy < 2; see envs/robosuite_eval.py). Requests and replies are pickled tuples on stdin / stdout, one per line
of the protocol below; anything robosuite prints goes to stderr.

  ("make", spec, seed)        a fresh env seeded with ``seed`` (robosuite draws its initial state from it);
                              -> {"obs": {key: array}, "frame": (H, W, 3) uint8 | None, "rerendered": int}
  ("step", actions, render)   run the (k, action_dim) absolute actions, stopping early at success;
                              -> {"obs": [per-step obs], "success": bool, "frames": [...], "state": (S,),
                                  "rerendered": camera renderings repeated over the chunk,
                                  "stages": the chunk's largest staged rewards (robosuite's ``staged_rewards()``;
                                  Square and Can: reach, grasp, lift, hover), or None for tasks without them}
  ("state",)                  -> the flattened MuJoCo state (robosuite's ``sim.get_state().flatten()``)
  ("privileged",)             -> object / robot poses for scripted experts, see ``privileged``
  ("close",)                  exit

spec: {"env_name", "robots", "camera_names", "image_size", "control_freq", "video_camera", "video_size"};
an empty camera_names list makes a low-dim env without any rendering (no OpenGL needed).
Camera frames that are noise rather than a scene (``roughness`` above ``NOISE_LEVELS``: an offscreen buffer read
back undrawn) are rendered again, up to ``RERENDER_TRIES`` times, and the reply's ``rerendered`` counts those
renderings. On the GPU machine (NVIDIA EGL) the first envs that 16 processes made at once in a freshly started
machine's first call returned noise after their reset frame, with or without a throw-away env made first, while the
demos' rendering never did (benchmarks/NOTES.md, session 28). Rendering again cured only 12-28% of those frames
(session 29), so the counts matter more than the cure: the evaluation reports what still reached the policy.
Control: OSC_POSE with absolute position + axis-angle targets in the world frame (robomimic's
``control_delta=False``), gripper in [-1, 1].
"""

from __future__ import annotations

import os
import pickle
import sys

import numpy as np


def make_env(spec: dict, seed: int):
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    controller = load_composite_controller_config(controller="BASIC", robot=spec["robots"][0])
    for part in controller["body_parts"].values():
        if part.get("type") == "OSC_POSE":
            part["input_type"] = "absolute"
            part["input_ref_frame"] = "world"
    cameras = list(spec["camera_names"])
    render = bool(cameras) or bool(spec.get("video_camera"))
    np.random.seed(seed % 2**32)
    return robosuite.make(
        spec["env_name"],
        robots=list(spec["robots"]),
        controller_configs=controller,
        has_renderer=False,
        has_offscreen_renderer=render,
        use_camera_obs=bool(cameras),
        camera_names=cameras or "agentview",
        camera_heights=spec["image_size"],
        camera_widths=spec["image_size"],
        control_freq=spec["control_freq"],
        reward_shaping=False,
        ignore_done=True,
        seed=seed,
    )


# A camera frame whose mean adjacent-pixel difference exceeds this many levels (0-255) is noise, not a scene: rendered
# 84x84 Square views measure ~4, offscreen buffers read back undrawn ~75, uniform noise 85.3.
NOISE_LEVELS = 30.0
RERENDER_TRIES = 3


def roughness(frames: np.ndarray) -> np.ndarray:
    """Mean absolute difference of horizontally adjacent pixels. frames: (..., H, W, C) uint8 -> (...) levels."""
    f = frames.astype(np.int16)
    return np.abs(f[..., :, 1:, :] - f[..., :, :-1, :]).mean(axis=(-3, -2, -1))


def render_camera(env, camera: str, size: int) -> np.ndarray:
    """``camera``'s frame of the current state as robosuite's ``<camera>_image`` observation gives it (the sensor's
    own render call and row order), without touching the observables' sampling: (size, size, 3) uint8."""
    from robosuite import macros
    from robosuite.utils.mjcf_utils import IMAGE_CONVENTION_MAPPING

    frame = env.sim.render(camera_name=camera, width=size, height=size)
    return np.ascontiguousarray(frame[:: IMAGE_CONVENTION_MAPPING[macros.IMAGE_CONVENTION]])


def observation(env, raw: dict, spec: dict) -> tuple[dict, int]:
    """A robosuite observation as numpy arrays, its noise camera frames rendered again (``render_camera``) ->
    (obs, renderings repeated). A frame still noise after ``RERENDER_TRIES`` renderings is returned as it is."""
    obs = {k: np.asarray(v) for k, v in raw.items()}
    rerendered = 0
    for camera in spec["camera_names"]:
        key = f"{camera}_image"
        for _ in range(RERENDER_TRIES):
            if roughness(obs[key]) <= NOISE_LEVELS:
                break
            obs[key] = render_camera(env, camera, spec["image_size"])
            rerendered += 1
    return obs, rerendered


def _frame(env, spec: dict):
    cam = spec.get("video_camera")
    if not cam:
        return None
    size = spec.get("video_size", 256)
    return env.sim.render(camera_name=cam, width=size, height=size)[::-1].copy()  # OpenGL rows are bottom-up


def privileged(env) -> dict:
    """World-frame poses a scripted expert may use: the controlled site's position (3, m) and rotation matrix
    (3, 3), the gripper's finger opening (2,), and for every object body (``obj_body_id`` of the env) its
    position and rotation matrix, plus named sites of the Square task's peg and nut handle."""
    arm = env.robots[0].part_controllers["right"]
    out = {
        "eef_pos": np.array(arm.ref_pos),
        "eef_mat": np.array(arm.ref_ori_mat),
        "gripper_qpos": np.array(env.sim.data.qpos[env.robots[0]._ref_gripper_joint_pos_indexes["right"]]),
    }
    for name, body_id in getattr(env, "obj_body_id", {}).items():
        out[f"{name}_pos"] = np.array(env.sim.data.body_xpos[body_id])
        out[f"{name}_mat"] = np.array(env.sim.data.body_xmat[body_id]).reshape(3, 3)
    if hasattr(env, "cube_body_id"):
        out["cube_pos"] = np.array(env.sim.data.body_xpos[env.cube_body_id])
        out["cube_mat"] = np.array(env.sim.data.body_xmat[env.cube_body_id]).reshape(3, 3)
    if hasattr(env, "peg1_body_id"):
        out["square_peg_pos"] = np.array(env.sim.data.body_xpos[env.peg1_body_id])
    if hasattr(env, "nuts"):
        for nut in env.nuts:
            sid = env.sim.model.site_name2id(nut.important_sites["handle"])
            out[f"{nut.name}_handle_pos"] = np.array(env.sim.data.site_xpos[sid])
    return out


def serve(inp, out) -> None:
    env, spec = None, None
    while True:
        try:
            request = pickle.load(inp)
        except EOFError:
            return
        op = request[0]
        if op == "make":
            if env is not None:
                env.close()
            spec, seed = request[1], request[2]
            env = make_env(spec, seed)
            obs, rerendered = observation(env, env.reset(), spec)
            reply = {"obs": obs, "frame": _frame(env, spec), "rerendered": rerendered}
        elif op == "step":
            actions, render = request[1], request[2]
            obs, frames, success, stages, rerendered = [], [], False, None, 0
            staged = getattr(env, "staged_rewards", None)  # the tasks with a staged reward (Square, Can, Stack)
            for action in actions:
                raw, _, _, _ = env.step(np.asarray(action, np.float64))
                step_obs, n = observation(env, raw, spec)
                obs.append(step_obs)
                rerendered += n
                if render:
                    frames.append(_frame(env, spec))
                if staged is not None:
                    now = np.asarray(staged(), np.float64)
                    stages = now if stages is None else np.maximum(stages, now)
                if env._check_success():
                    success = True
                    break
            reply = {
                "obs": obs,
                "success": success,
                "frames": frames,
                "state": env.sim.get_state().flatten(),
                "stages": None if stages is None else stages.tolist(),
                "rerendered": rerendered,
            }
        elif op == "state":
            reply = env.sim.get_state().flatten()
        elif op == "privileged":
            reply = privileged(env)
        elif op == "close":
            if env is not None:
                env.close()
            return
        else:
            reply = ValueError(f"robosuite worker: unknown request {op!r}")
        pickle.dump(reply, out)
        out.flush()


def main() -> None:
    if "--help" in sys.argv or "-h" in sys.argv:
        print(__doc__)
        return
    inp, out = sys.stdin.buffer, os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # robosuite's prints must not corrupt the reply stream
    serve(inp, out)


if __name__ == "__main__":
    main()
