r"""Run an exported policy on a ROS 2 robot: camera + state topics in, timestamped action chunks out.

  python -m dp_jax.bridge --policy=policy/ [--transport=auto|rclpy|dds] [--camera_topics=/camera/image_raw] \
      [--state_topics=/pusht/block_keypoints,/joint_states --state_sizes=18,2 --joint_topic=/joint_states] \
      [--action_topic=/dp_jax/action_chunk] [--stale_ms=300 --lead_ms=10 --max_step=40] [--summary=FILE]

Receive path (transport threads): every message is checked (NaN / inf / wrong size / wrong image format are
refused and counted) and stored in a per-topic ring buffer of (stamp, value).

Control thread, once per new frame of the first camera topic (at most at the control rate, one cycle per
--replan_every periods): the To observation frames are stamped one control period apart ending at that frame's
stamp; each stream contributes its last sample stamped at or before each of them (`dp_jax.scheduling`). Images
feed the policy's image observations in --camera_topics order (a keypoint policy uses the camera only as the
clock and a liveness signal); the --state_topics positions, concatenated in order, form its vector observation.
Action i of the chunk is due at obs time + i * dt; those due within --lead_ms of the moment the chunk is ready
are dropped, the rest are limited to --max_step per action from the command before them and clipped to the
--workspace_low/high box, and go out as one trajectory_msgs/JointTrajectory (header.stamp = obs time,
time_from_start = i * dt). A new chunk replaces the previous chunk's not-yet-executed tail (the robot side keeps
the older actions due before its first one).

Watchdog (armed once every input topic has delivered a valid message): when any input topic has had no valid
message for --stale_ms, the bridge publishes one empty
JointTrajectory (ROS 2 controllers read it as "stop and hold the current position") and nothing else until
every stream is fresh again.

Exit (Ctrl-C, SIGTERM or --duration_s) writes --summary: cycles, p50/p99 receive->publish latency (arrival of
the camera frame -> chunk handed to the transport), dropped actions, watchdog events, rejected messages.
--cycle_log appends one JSON line per cycle. The bridge needs jax, numpy and the transport (the `robot` extra).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dp_jax import scheduling
from dp_jax.transport import messages as m


@dataclass
class BridgeConfig:
    """What the bridge reads, publishes and enforces. Units: ms, Hz, and the policy's action units."""

    camera_topics: list[str]
    state_topics: list[str]
    state_sizes: list[int]
    joint_topic: str  # one of state_topics: the robot's own joints (reference of the max step), size = action dim
    joint_names: list[str]
    action_topic: str = "/dp_jax/action_chunk"
    control_hz: float = 10.0
    stale_ms: float = 300.0
    lead_ms: float = 10.0
    workspace_low: list[float] = field(default_factory=lambda: [0.0, 0.0])
    workspace_high: list[float] = field(default_factory=lambda: [512.0, 512.0])
    max_step: float = 40.0
    replan_every: int = 1
    buffer_len: int = 64
    seed: int = 0


class StreamBuffer:
    """Ring buffer of one topic's (stamp ns, value), ascending stamps, plus the arrival time of the newest."""

    def __init__(self, capacity: int):
        self.stamps: deque[int] = deque(maxlen=capacity)
        self.values: deque = deque(maxlen=capacity)
        self.arrival_ns: int | None = None
        self.arrival_of_stamp: dict[int, int] = {}

    def push(self, stamp_ns: int, value, arrival_ns: int) -> str | None:
        """Stores a sample; refuses (returns why) one not stamped after the newest stored."""
        if self.stamps and stamp_ns <= self.stamps[-1]:
            return f"stamp {stamp_ns} not after the previous {self.stamps[-1]}"
        if len(self.stamps) == self.stamps.maxlen:
            self.arrival_of_stamp.pop(self.stamps[0], None)
        self.stamps.append(stamp_ns)
        self.values.append(value)
        self.arrival_ns = arrival_ns
        self.arrival_of_stamp[stamp_ns] = arrival_ns
        return None


class Bridge:
    """Policy <-> transport. policy: an ExportedPolicy (obs_spec, n_obs_steps, manifest, __call__)."""

    def __init__(self, policy, transport, config: BridgeConfig, cycle_log: str | None = None):
        self.policy, self.transport, self.cfg = policy, transport, config
        c = config
        spec = policy.obs_spec
        self.image_keys = [k for k, s in spec.items() if len(s["shape"]) == 3]
        vector_keys = [k for k, s in spec.items() if len(s["shape"]) == 1]
        if len(vector_keys) + len(self.image_keys) != len(spec) or len(vector_keys) > 1:
            raise ValueError(f"--policy: observations {dict(spec)} are not images (H, W, 3) plus one vector")
        if not c.camera_topics:
            raise ValueError("--camera_topics: at least one camera topic is needed (the first one is the clock)")
        if self.image_keys and len(self.image_keys) != len(c.camera_topics):
            raise ValueError(
                f"--camera_topics: {len(c.camera_topics)} topics for the policy's {len(self.image_keys)} images"
            )
        if len(c.state_sizes) != len(c.state_topics):
            raise ValueError("--state_sizes: one size per --state_topics entry")
        self.vector_key = vector_keys[0] if vector_keys else None
        want = spec[self.vector_key]["shape"][0] if self.vector_key else 0
        if sum(c.state_sizes) != want:
            raise ValueError(f"--state_sizes: they add up to {sum(c.state_sizes)}, the policy's vector has {want}")
        self.action_dim = policy.manifest["action"]["dim"]
        if c.joint_topic not in c.state_topics:
            raise ValueError(f"--joint_topic: {c.joint_topic} is not one of --state_topics")
        if c.state_sizes[c.state_topics.index(c.joint_topic)] != self.action_dim:
            raise ValueError(f"--joint_topic: {c.joint_topic} must carry the {self.action_dim} action joints")
        if len(c.joint_names) != self.action_dim:
            raise ValueError(f"--joint_names: {len(c.joint_names)} names for {self.action_dim} action dimensions")
        for flag, box in (("--workspace_low", c.workspace_low), ("--workspace_high", c.workspace_high)):
            if len(box) != self.action_dim:
                raise ValueError(f"{flag}: {len(box)} values for {self.action_dim} action dimensions")
        if not np.all(np.asarray(c.workspace_low) < np.asarray(c.workspace_high)) or c.max_step <= 0:
            raise ValueError("--workspace_low must be below --workspace_high and --max_step positive")

        self.To = policy.n_obs_steps
        self.Ta = policy.manifest["n_action_steps"]
        self.dt_ns = round(1e9 / c.control_hz)
        self.sizes = dict(zip(c.state_topics, c.state_sizes))
        self.image_shapes = {t: spec[k]["shape"] for t, k in zip(c.camera_topics, self.image_keys)}
        self.buffers = {t: StreamBuffer(c.buffer_len) for t in [*c.camera_topics, *c.state_topics]}
        self._lock = threading.Lock()
        self._new_frame = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="dp_jax-bridge-control", daemon=True)
        self._publish = transport.publisher(c.action_topic, m.JOINT_TRAJECTORY, reliable=True)
        self._cycle_log_path = cycle_log

        self.sched_times = np.zeros(0, np.int64)
        self.sched_actions = np.zeros((0, self.action_dim))
        self.latencies_ms: list[float] = []
        self.policy_ms: list[float] = []
        self.stats = {"cycles": 0, "chunks_published": 0, "actions_published": 0, "dropped_actions": 0,
                      "chunks_all_late": 0, "not_ready": 0, "watchdog_events": 0, "holds_published": 0}  # fmt: skip
        self.rejected = {t: 0 for t in self.buffers}
        self.holding = False
        self._last_anchor: int | None = None

    # ---------------------------------------------------------------- receive path (transport threads)
    def _reject(self, topic: str, why: str) -> None:
        with self._lock:
            self.rejected[topic] += 1
        print(f"bridge: refused a message on {topic}: {why}", file=sys.stderr, flush=True)

    def _store(self, topic: str, stamp_ns: int, value) -> None:
        with self._lock:
            why = self.buffers[topic].push(stamp_ns, value, time.monotonic_ns())
            if why is None and topic == self.cfg.camera_topics[0]:
                self._new_frame.notify()
        if why:
            self._reject(topic, why)

    def on_image(self, topic: str, msg: m.Image) -> None:
        why = scheduling.image_problem(
            msg.height, msg.width, msg.encoding, msg.step, len(msg.data), self.image_shapes.get(topic)
        )
        if why:
            return self._reject(topic, why)
        self._store(topic, msg.stamp_ns, msg.to_array() if topic in self.image_shapes else None)

    def on_state(self, topic: str, msg: m.JointState) -> None:
        why = scheduling.vector_problem(msg.position, self.sizes[topic])
        if why:
            return self._reject(topic, why)
        self._store(topic, msg.stamp_ns, np.asarray(msg.position, np.float64))

    # ---------------------------------------------------------------- control thread
    def warm_up(self) -> None:
        """One policy call on zeros, so that compilation happens before the first real cycle."""
        obs = {k: np.zeros((1, self.To, *s["shape"]), s["dtype"]) for k, s in self.policy.obs_spec.items()}
        self.policy(obs, np.zeros(2, np.uint32))

    def start(self) -> None:
        for t in self.cfg.camera_topics:
            self.transport.subscribe(t, m.IMAGE, lambda msg, t=t: self.on_image(t, msg))
        for t in self.cfg.state_topics:
            self.transport.subscribe(t, m.JOINT_STATE, lambda msg, t=t: self.on_state(t, msg))
        self._thread.start()

    def stop(self) -> dict:
        """Stops the control thread; returns the summary."""
        self._stop.set()
        with self._lock:
            self._new_frame.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        return self.summary()

    def _loop(self) -> None:
        with open(self._cycle_log_path, "a") if self._cycle_log_path else contextlib.nullcontext() as log:
            self._run(log)

    def _run(self, log) -> None:
        stale_ns = int(self.cfg.stale_ms * 1e6)
        wait_s = min(self.dt_ns, stale_ns) / 4e9
        min_gap = (self.cfg.replan_every - 0.5) * self.dt_ns
        seen = None  # the newest anchor frame looked at
        while not self._stop.is_set():
            with self._lock:
                anchor_buf = self.buffers[self.cfg.camera_topics[0]]
                if not anchor_buf.stamps or anchor_buf.stamps[-1] == seen:
                    self._new_frame.wait(timeout=wait_s)  # no frame since the last look: wait for one
                arrivals = {t: b.arrival_ns for t, b in self.buffers.items()}
                anchor = seen = anchor_buf.stamps[-1] if anchor_buf.stamps else None
            if self._stop.is_set():
                break
            if any(a is None for a in arrivals.values()):
                continue  # the watchdog arms once every stream has delivered: until then nothing is published
            stale = scheduling.stale_streams(arrivals, time.monotonic_ns(), stale_ns)
            if stale:
                if not self.holding:
                    self._hold(stale)
                continue
            if self.holding:
                self.holding = False
                print("bridge: all streams fresh again, resuming", file=sys.stderr, flush=True)
            if anchor is None or (self._last_anchor is not None and anchor < self._last_anchor + min_gap):
                continue
            self._cycle(anchor, log)

    def _hold(self, stale: list[str]) -> None:
        self.holding = True
        self.stats["watchdog_events"] += 1
        self._publish(m.JointTrajectory(time.time_ns(), list(self.cfg.joint_names), np.zeros(0, np.int64),
                                        np.zeros((0, self.action_dim))))  # fmt: skip
        self.stats["holds_published"] += 1
        self.sched_times, self.sched_actions = self.sched_times[:0], self.sched_actions[:0]
        print(f"bridge: watchdog: {', '.join(stale)} stale > {self.cfg.stale_ms} ms; holding position",
              file=sys.stderr, flush=True)  # fmt: skip

    def _observation(self, anchor: int):
        """{key: (1, To, ...)} aligned on the anchor stamp, the robot's latest joints (D,), the anchor's arrival;
        None if a stream has no sample at or before the oldest frame's stamp yet."""
        stamps = scheduling.obs_stamps(anchor, self.To, self.dt_ns)
        with self._lock:
            picked = {}
            for t, b in self.buffers.items():
                idx = scheduling.align_indices(np.fromiter(b.stamps, np.int64, len(b.stamps)), stamps)
                if idx[0] < 0:
                    return None
                picked[t] = [b.values[i] for i in idx]
            arrival = self.buffers[self.cfg.camera_topics[0]].arrival_of_stamp[anchor]
            joints = self.buffers[self.cfg.joint_topic].values[-1]
        obs = {k: np.stack(picked[t])[None] for t, k in zip(self.cfg.camera_topics, self.image_keys)}
        if self.vector_key:
            vec = np.concatenate([np.stack(picked[t]) for t in self.cfg.state_topics], axis=1)
            obs[self.vector_key] = vec[None].astype(self.policy.obs_spec[self.vector_key]["dtype"])
        return obs, joints, arrival

    def _cycle(self, anchor: int, log) -> None:
        got = self._observation(anchor)
        if got is None:
            self.stats["not_ready"] += 1
            return
        self._last_anchor = anchor
        obs, joints, arrival = got
        cycle = self.stats["cycles"]
        self.stats["cycles"] += 1
        t0 = time.monotonic_ns()
        chunk = np.asarray(self.policy(obs, np.array([self.cfg.seed, cycle], np.uint32)))[0, : self.Ta]
        self.policy_ms.append((time.monotonic_ns() - t0) / 1e6)
        times = scheduling.action_times(anchor, len(chunk), self.dt_ns)
        times, chunk, dropped = scheduling.drop_past(times, chunk, time.time_ns(), int(self.cfg.lead_ms * 1e6))
        self.stats["dropped_actions"] += dropped
        record = {"cycle": cycle, "obs_stamp_ns": anchor, "dropped": dropped, "published": len(times)}
        if len(times):
            before = self.sched_times < times[0]
            prev = self.sched_actions[before][-1] if before.any() else joints
            c = self.cfg
            chunk = scheduling.clip_actions(chunk, prev, c.workspace_low, c.workspace_high, c.max_step)
            self._publish(m.JointTrajectory(anchor, list(c.joint_names), times - anchor, chunk))
            latency = (time.monotonic_ns() - arrival) / 1e6
            self.latencies_ms.append(latency)
            record["latency_ms"] = latency
            self.sched_times, self.sched_actions = scheduling.replace_tail(
                self.sched_times, self.sched_actions, times, chunk
            )
            self.stats["chunks_published"] += 1
            self.stats["actions_published"] += len(times)
        else:
            self.stats["chunks_all_late"] += 1
        if log:
            log.write(json.dumps(record) + "\n")
            log.flush()

    def summary(self) -> dict:
        lat = scheduling.latency_summary(self.latencies_ms)
        pol = scheduling.latency_summary(self.policy_ms)
        return {
            **self.stats,
            "latency_p50_ms": lat["p50_ms"],
            "latency_p99_ms": lat["p99_ms"],
            "latency_max_ms": lat["max_ms"],
            "policy_p50_ms": pol["p50_ms"],
            "rejected_messages": dict(self.rejected),
            "control_hz": self.cfg.control_hz,
            "n_obs_steps": self.To,
            "n_action_steps": self.Ta,
        }


def write_json(path: str | Path, data: dict) -> None:
    """Writes data as JSON through a temporary file renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600
    os.replace(tmp, path)


def main(argv):
    from absl import app, flags

    from dp_jax.runtime import ExportedPolicy
    from dp_jax.transport import make_transport

    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    f = flags.FLAGS
    if not f.policy:
        raise app.UsageError("--policy is required")
    if not Path(f.policy).is_dir():
        raise FileNotFoundError(f"--policy: {f.policy} is not a directory (an exported policy, see dp_jax.export)")
    policy = ExportedPolicy(f.policy, backend=f.backend)
    hz = f.control_hz or policy.manifest.get("control_hz")
    if not hz:
        raise ValueError("--control_hz: the policy's manifest has no control rate; give one")
    try:
        config = BridgeConfig(
            camera_topics=f.camera_topics, state_topics=f.state_topics, state_sizes=[int(x) for x in f.state_sizes],
            joint_topic=f.joint_topic, joint_names=f.joint_names, action_topic=f.action_topic, control_hz=hz,
            stale_ms=f.stale_ms, lead_ms=f.lead_ms, workspace_low=[float(x) for x in f.workspace_low],
            workspace_high=[float(x) for x in f.workspace_high], max_step=f.max_step, replan_every=f.replan_every,
            seed=f.seed,
        )  # fmt: skip
    except ValueError as e:
        raise ValueError(f"--state_sizes / --workspace_low / --workspace_high: not numbers ({e})") from None
    transport = make_transport(f.transport, f.domain_id, "dp_jax_bridge")
    bridge = Bridge(policy, transport, config, f.cycle_log or None)
    bridge.warm_up()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    bridge.start()
    print(f"bridge: running {f.policy} at {hz} Hz; publishing {config.action_topic}", flush=True)
    try:
        done.wait(f.duration_s if f.duration_s > 0 else None)
    except KeyboardInterrupt:
        pass
    summary = bridge.stop()
    transport.close()
    if f.summary:
        write_json(f.summary, summary)
    print(json.dumps(summary), flush=True)


def define_flags():
    from absl import flags

    flags.DEFINE_string("policy", None, "Exported policy directory (python -m dp_jax.export).")
    flags.DEFINE_enum(
        "backend", "xla", ["xla", "unet_kernels"],
        "dp_jax.runtime backend: xla, or unet_kernels (NVIDIA GPU + CuPy, policies exported with --unet_kernels).",
    )  # fmt: skip
    flags.DEFINE_enum("transport", "auto", ["auto", "rclpy", "dds"], "auto: rclpy if it imports, else dds.")
    flags.DEFINE_integer("domain_id", int(os.environ.get("ROS_DOMAIN_ID", "0")), "ROS 2 / DDS domain.")
    flags.DEFINE_list("camera_topics", ["/camera/image_raw"], "sensor_msgs/Image topics; the first is the clock.")
    flags.DEFINE_list(
        "state_topics", ["/pusht/block_keypoints", "/joint_states"], "sensor_msgs/JointState topics."
    )
    flags.DEFINE_list("state_sizes", ["18", "2"], "Positions per --state_topics entry (others are refused).")
    flags.DEFINE_string("joint_topic", "/joint_states", "The robot's own joints among --state_topics.")
    flags.DEFINE_list("joint_names", ["x", "y"], "Joint names of the published trajectory.")
    flags.DEFINE_string("action_topic", "/dp_jax/action_chunk", "trajectory_msgs/JointTrajectory output topic.")
    flags.DEFINE_float("control_hz", None, "Control rate (default: the policy manifest's).")
    flags.DEFINE_float("stale_ms", 300.0, "Watchdog: hold when any input topic is silent for longer.")
    flags.DEFINE_float("lead_ms", 10.0, "Drop actions due sooner than this after the chunk is ready.")
    flags.DEFINE_list("workspace_low", ["0", "0"], "Lower corner of the action box.")
    flags.DEFINE_list("workspace_high", ["512", "512"], "Upper corner of the action box.")
    flags.DEFINE_float("max_step", 40.0, "Largest change per action and axis, in action units.")
    flags.DEFINE_integer("replan_every", 1, "Control periods between policy calls.")
    flags.DEFINE_integer("seed", 0, "Sampler seed (key data [seed, cycle]).")
    flags.DEFINE_float("duration_s", 0.0, "Stop after this long (0: until Ctrl-C or SIGTERM).")
    flags.DEFINE_string("summary", "bridge_summary.json", "JSON summary written on exit ('' for none).")
    flags.DEFINE_string("cycle_log", "", "Append one JSON line per cycle here ('' for none).")


if __name__ == "__main__":
    from dp_jax import cli

    define_flags()
    cli.run(main)
