r"""A simulated ROS 2 robot for the bridge: gym-pusht's Push-T, played in real time over the same transport.

  python tools/sim_robot.py --task=pusht [--seed=100000] [--max_steps=300] [--control_hz=10] [--out=FILE]

Every control period (tick) it first publishes the observations, all stamped with the tick's time
(time.time_ns), then executes the newest scheduled action due by the tick, to within half a period (trajectory
points from --action_topic, each due at header.stamp + time_from_start; a new trajectory replaces the scheduled
tail from its first point on; an empty one means hold the current position), and steps the env once:
* --camera_topic: sensor_msgs/Image, the 96x96 rgb8 observation render (the bridge's clock);
* --keypoint_topic: sensor_msgs/JointState, the block's 9 keypoints (x0, y0, ...; 18 positions, pixels), what a
  perception module would report;
* --joint_topic: sensor_msgs/JointState, the pusher position (x, y) in pixels.
The episode starts at the first trajectory and lasts --max_steps
env steps (or until the block covers the goal); before a first target arrives, and after a hold, the pusher
holds its position. Writes --out: max reward, steps, every executed action's due and execution time, every
received trajectory's arrival time, stamp and point times.

Fault injection for tests: --stop_camera_after=N stops the camera after N published frames;
--nan_state_at=N publishes a NaN pusher position as the N-th joint-state message.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
from absl import app, flags

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dp_jax import cli, scheduling
from dp_jax.bridge import write_json
from dp_jax.transport import make_transport
from dp_jax.transport import messages as m

flags.DEFINE_enum("task", "pusht", ["pusht"], "Simulated task.")
flags.DEFINE_integer("seed", 100000, "Initial state: the original env's seeded reset (paper test seeds 100000+).")
flags.DEFINE_integer("max_steps", 300, "Env steps of the episode (the paper's Push-T limit is 300).")
flags.DEFINE_float("control_hz", 10.0, "Control and camera rate.")
flags.DEFINE_enum("transport", "auto", ["auto", "rclpy", "dds"], "auto: rclpy if it imports, else dds.")
flags.DEFINE_integer("domain_id", 0, "ROS 2 / DDS domain.")
flags.DEFINE_string("camera_topic", "/camera/image_raw", "Camera output topic.")
flags.DEFINE_string("keypoint_topic", "/pusht/block_keypoints", "Block keypoint output topic.")
flags.DEFINE_string("joint_topic", "/joint_states", "Pusher position output topic.")
flags.DEFINE_string("action_topic", "/dp_jax/action_chunk", "trajectory_msgs/JointTrajectory input topic.")
flags.DEFINE_float("start_timeout_s", 60.0, "Give up when no trajectory arrives for this long after start.")
flags.DEFINE_string("out", "", "JSON summary of the episode ('' for stdout only).")
flags.DEFINE_integer(
    "stop_camera_after", -1, "Fault injection: stop the camera after this many frames (-1: never)."
)
flags.DEFINE_integer("nan_state_at", -1, "Fault injection: the N-th joint-state message carries NaN (-1: never).")


class Schedule:
    """Received action chunks merged into one time-ordered schedule (shared by the transport's thread)."""

    def __init__(self, action_dim: int):
        self.lock = threading.Lock()
        self.times = np.zeros(0, np.int64)
        self.actions = np.zeros((0, action_dim))
        self.received: list[dict] = []  # arrival (time_ns) and point times of every trajectory
        self.hold = False
        self.first = threading.Event()

    def on_trajectory(self, msg: m.JointTrajectory) -> None:
        arrival = time.time_ns()
        times = msg.times_ns
        with self.lock:
            self.received.append({"arrival_ns": arrival, "stamp_ns": msg.stamp_ns, "times_ns": times.tolist()})
            if len(times) == 0:
                self.times, self.actions, self.hold = self.times[:0], self.actions[:0], True
            elif msg.positions.shape == (len(times), self.actions.shape[1]) and np.isfinite(msg.positions).all():
                self.times, self.actions = scheduling.replace_tail(self.times, self.actions, times, msg.positions)
                self.hold = False
        self.first.set()


def main(argv):
    from envs import pusht_reference as pr

    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    f = flags.FLAGS
    if f.max_steps <= 0 or f.control_hz <= 0:
        raise ValueError("--max_steps and --control_hz must be positive")
    dt_ns = round(1e9 / f.control_hz)
    env = pr.make_env("keypoint")
    pr.reset_to_reference_state(env, pr.reference_initial_state(f.seed), seed=f.seed)
    schedule = Schedule(action_dim=2)
    transport = make_transport(f.transport, f.domain_id, "dp_jax_sim_robot")
    transport.subscribe(f.action_topic, m.JOINT_TRAJECTORY, schedule.on_trajectory, reliable=True)
    pub_camera = transport.publisher(f.camera_topic, m.IMAGE)
    pub_keypoints = transport.publisher(f.keypoint_topic, m.JOINT_STATE)
    pub_joints = transport.publisher(f.joint_topic, m.JOINT_STATE)

    names = [f"kp{i}_{c}" for i in range(9) for c in "xy"]
    target = np.array(env.agent.position, np.float64)
    executed, max_reward, steps, frames, joint_msgs, success = [], 0.0, 0, 0, 0, False
    last_exec = -1
    start = time.monotonic()
    tick = time.monotonic_ns()
    while steps < f.max_steps and not success:
        now = time.time_ns()  # sensors are sampled at the tick, then the command due at the tick is applied
        if f.stop_camera_after < 0 or frames < f.stop_camera_after:
            pub_camera(m.Image.from_array(now, pr.get_image_obs(env)[0]))
            frames += 1
        pub_keypoints(m.JointState(now, names, pr.get_keypoint_obs(env)[:18].astype(np.float64)))
        agent = np.array(env.agent.position, np.float64)
        joint_msgs += 1
        if joint_msgs == f.nan_state_at:
            agent[:] = np.nan
        pub_joints(m.JointState(now, ["x", "y"], agent))
        if schedule.first.is_set():
            with schedule.lock:
                # the newest action due by this tick, to within half a period (ticks quantize time)
                i = scheduling.due_index(schedule.times, now + dt_ns // 2, last_exec)
                if i >= 0:
                    target, last_exec = schedule.actions[i].copy(), int(schedule.times[i])
                    executed.append({"due_ns": last_exec, "exec_ns": now, "action": target.tolist()})
                elif schedule.hold:
                    target, schedule.hold = np.array(env.agent.position, np.float64), False
            _, reward, terminated, _, _ = env.step(target)
            steps += 1
            max_reward, success = max(max_reward, float(reward)), bool(terminated)
        elif time.monotonic() - start > f.start_timeout_s:
            raise ValueError(f"--action_topic: no trajectory on {f.action_topic} within {f.start_timeout_s} s")
        tick += dt_ns
        time.sleep(max(0.0, (tick - time.monotonic_ns()) / 1e9))
    env.close()
    transport.close()
    with schedule.lock:
        received = list(schedule.received)
    summary = {
        "task": f.task, "seed": f.seed, "steps": steps, "max_reward": max_reward, "success": success,
        "camera_frames": frames, "executed": executed, "received": received,
    }  # fmt: skip
    if f.out:
        write_json(f.out, summary)
    print(f"sim_robot: {steps} steps, max reward {max_reward:.3f}, {len(executed)} actions executed", flush=True)


if __name__ == "__main__":
    cli.run(main)
