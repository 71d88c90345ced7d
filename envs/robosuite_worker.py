"""One robosuite environment in its own process, driven over pipes: ``python -m envs.robosuite_worker``.

Needs only numpy and robosuite (no JAX), so it may run under another interpreter than dp_jax's (robosuite pins
numpy < 2; see envs/robosuite_eval.py). Requests and replies are pickled tuples on stdin / stdout, one per line
of the protocol below; anything robosuite prints goes to stderr.

  ("make", spec, seed)        a fresh env seeded with ``seed`` (robosuite draws its initial state from it);
                              -> {"obs": {key: array}, "frame": (H, W, 3) uint8 | None}
  ("step", actions, render)   run the (k, action_dim) absolute actions, stopping early at success;
                              -> {"obs": [per-step obs], "success": bool, "frames": [...], "state": (S,),
                                  "stages": the chunk's largest staged rewards (robosuite's ``staged_rewards()``;
                                  Square and Can: reach, grasp, lift, hover), or None for tasks without them}
  ("state",)                  -> the flattened MuJoCo state (robosuite's ``sim.get_state().flatten()``)
  ("privileged",)             -> object / robot poses for scripted experts, see ``privileged``
  ("close",)                  exit

spec: {"env_name", "robots", "camera_names", "image_size", "control_freq", "video_camera", "video_size"};
an empty camera_names list makes a low-dim env without any rendering (no OpenGL needed).
A process makes, resets and closes one env before its first real one, so that no episode runs on the first env (and
first offscreen rendering context) of a process. That is how the demos' images are rendered: ``render_states``
(envs/robosuite_expert.py) loads each recorded model with ``reset_from_xml_string``, which closes the process's
first env, context included, before any frame. On the GPU machine (NVIDIA EGL) the first envs that 16 fresh
processes made at once rendered noise after their reset frame, in a freshly started machine's first call, and not on
a warm machine (benchmarks/NOTES.md, session 28); whether this throw-away prevents that was not separated from the
machine having rendered once. The evaluation counts noise frames either way (envs/robosuite_eval.py).
DP_JAX_ROBOSUITE_DISCARD_FIRST_ENV=0 turns it off (for the A/B; one make and reset fewer per worker).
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


def _obs(raw: dict) -> dict:
    return {k: np.asarray(v) for k, v in raw.items()}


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
            if env is None and os.environ.get("DP_JAX_ROBOSUITE_DISCARD_FIRST_ENV", "1") != "0":
                discarded = make_env(spec, seed)
                discarded.reset()
                discarded.close()
            env = make_env(spec, seed)
            reply = {"obs": _obs(env.reset()), "frame": _frame(env, spec)}
        elif op == "step":
            actions, render = request[1], request[2]
            obs, frames, success, stages = [], [], False, None
            staged = getattr(env, "staged_rewards", None)  # the tasks with a staged reward (Square, Can, Stack)
            for action in actions:
                raw, _, _, _ = env.step(np.asarray(action, np.float64))
                obs.append(_obs(raw))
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
