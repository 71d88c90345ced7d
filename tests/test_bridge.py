"""Robot bridge logic without a network: scheduling functions by hand, observation assembly, CDR encoding."""

import time
from typing import ClassVar

import numpy as np
import pytest

from dp_jax import scheduling as s
from dp_jax.bridge import Bridge, BridgeConfig, StreamBuffer
from dp_jax.transport import messages as m


def test_align_picks_last_sample_at_or_before_each_stamp():
    np.testing.assert_array_equal(s.obs_stamps(1000, 3, 100), [800, 900, 1000])
    samples = np.array([10, 20, 30])
    np.testing.assert_array_equal(s.align_indices(samples, np.array([5, 20, 25, 40])), [-1, 1, 1, 2])


def test_action_times_and_drop_of_past_actions():
    times = s.action_times(100, 4, 100)
    np.testing.assert_array_equal(times, [100, 200, 300, 400])
    actions = np.arange(8.0).reshape(4, 2)
    kept_t, kept_a, dropped = s.drop_past(times, actions, now_ns=190, lead_ns=10)  # 200 is not > 200: dropped
    np.testing.assert_array_equal(kept_t, [300, 400])
    np.testing.assert_array_equal(kept_a, [[4, 5], [6, 7]])
    assert dropped == 2


def test_new_chunk_replaces_the_unexecuted_tail():
    times, actions = np.array([100, 200, 300]), np.array([[1.0], [2.0], [3.0]])
    t, a = s.replace_tail(times, actions, np.array([250, 350]), np.array([[9.0], [8.0]]))
    np.testing.assert_array_equal(t, [100, 200, 250, 350])
    np.testing.assert_array_equal(a, [[1], [2], [9], [8]])
    t, a = s.replace_tail(times, actions, np.array([200]), np.array([[7.0]]))  # same time: the new one wins
    np.testing.assert_array_equal(t, [100, 200])
    np.testing.assert_array_equal(a, [[1], [7]])


def test_due_index_executes_newest_due_action_once():
    times = np.array([100, 200, 300])
    assert s.due_index(times, now_ns=250, last_executed_ns=-1) == 1
    assert s.due_index(times, now_ns=250, last_executed_ns=200) == -1
    assert s.due_index(times, now_ns=350, last_executed_ns=100) == 2


def test_clipping_to_max_step_then_workspace_box():
    actions = np.array([[5.0, -30.0], [50.0, 0.0], [600.0, 0.0]])
    out = s.clip_actions(actions, prev=np.zeros(2), low=np.zeros(2), high=np.full(2, 100.0), max_step=20.0)
    # [5, -20] -> box -> [5, 0]; then +20 on x per action: [25, 0], [45, 0]
    np.testing.assert_array_equal(out, [[5, 0], [25, 0], [45, 0]])
    out = s.clip_actions(np.array([[99.0, 99.0]]), np.array([90.0, 10.0]), np.zeros(2), np.full(2, 95.0), 20.0)
    np.testing.assert_array_equal(out, [[95, 30]])


def test_watchdog_and_message_checks():
    assert s.stale_streams({"cam": 1000, "state": 400, "new": None}, now_ns=1100, timeout_ns=500) == [
        "state",
        "new",
    ]
    assert s.vector_problem(np.array([1.0, np.nan]), 2) == "non-finite values (NaN or inf)"
    assert s.vector_problem(np.array([1.0, 2.0, 3.0]), 2) == "size 3, expected 2"
    assert s.vector_problem(np.array([1.0, 2.0]), 2) is None
    assert s.image_problem(2, 2, "rgb8", 6, 11) == "11 bytes for 2x2 (step 6), expected 12"
    assert s.image_problem(2, 2, "mono8", 2, 4).startswith("encoding 'mono8'")
    assert (
        s.image_problem(96, 96, "rgb8", 288, 96 * 288, shape=(84, 84, 3))
        == "frame 96x96, the policy expects 84x84"
    )
    buf = StreamBuffer(4)
    assert buf.push(10, "a", 1) is None and buf.push(10, "b", 2) == "stamp 10 not after the previous 10"
    assert s.latency_summary([1.0, 2.0, 3.0])["p50_ms"] == 2.0


class _FakePolicy:
    """Records the observation; returns a chunk whose action i is (i, 10 i)."""

    obs_spec: ClassVar = {"obs": {"shape": [3], "dtype": "float32"}}
    n_obs_steps = 2
    manifest: ClassVar = {"n_action_steps": 3, "action": {"dim": 2}}

    def __call__(self, obs, key_data):
        self.obs = obs
        return np.array([[[i, 10.0 * i] for i in range(4)]], np.float32)


class _FakeTransport:
    def __init__(self):
        self.sent = []

    def publisher(self, topic, msg_type, reliable=True):
        return self.sent.append

    def subscribe(self, topic, msg_type, callback, reliable=False):
        pass


def test_bridge_aligns_streams_and_publishes_clipped_future_actions():
    dt = 100_000_000  # 10 Hz
    cfg = BridgeConfig(["/cam"], ["/a", "/j"], [1, 2], "/j", ["x", "y"], control_hz=10, lead_ms=0,
                       workspace_low=[0, 0], workspace_high=[100, 100], max_step=15)  # fmt: skip
    policy, transport = _FakePolicy(), _FakeTransport()
    bridge = Bridge(policy, transport, cfg)
    t0 = time.time_ns() + 10**12  # 1000 s ahead, so that no action is in the past
    img = m.Image(0, "", 1, 1, "rgb8", 3, b"\0\0\0")
    for k in range(3):
        img.stamp_ns = t0 + k * dt
        bridge.on_image("/cam", img)
    bridge.on_state("/a", m.JointState(t0 - 5, ["a"], np.array([1.0])))
    bridge.on_state("/a", m.JointState(t0 + dt + 1, ["a"], np.array([2.0])))  # after the frame at t0 + dt
    bridge.on_state("/j", m.JointState(t0 + dt, ["x", "y"], np.array([50.0, 50.0])))
    bridge.on_state("/j", m.JointState(t0 + 2 * dt, ["x", "y"], np.array([60.0, np.nan])))  # refused
    assert bridge.rejected["/j"] == 1
    assert bridge._observation(t0 + dt) is None  # /j has nothing at or before t0
    bridge.on_state("/j", m.JointState(t0 + 2 * dt, ["x", "y"], np.array([60.0, 70.0])))
    bridge._cycle(t0 + 2 * dt, None)
    # frames at t0 + dt and t0 + 2 dt: /a -> 1.0 (t0 - 5) then 2.0 (t0 + dt + 1); /j -> (50, 50), (60, 70)
    np.testing.assert_array_equal(policy.obs["obs"], [[[1, 50, 50], [2, 60, 70]]])
    (traj,) = transport.sent
    assert traj.stamp_ns == t0 + 2 * dt and traj.joint_names == ["x", "y"]
    np.testing.assert_array_equal(traj.time_from_start_ns, [0, dt, 2 * dt])  # Ta = 3 of the 4 predicted
    # from the latest joints (60, 70), at most 15 per action: (0,0)->(45,55); (1,10)->(30,40); (2,20)->(15,25)
    np.testing.assert_array_equal(traj.positions, [[45, 55], [30, 40], [15, 25]])
    assert bridge.stats["chunks_published"] == 1 and bridge.stats["dropped_actions"] == 0


def test_bridge_refuses_inconsistent_configuration():
    cfg = BridgeConfig(["/cam"], ["/a", "/j"], [2, 2], "/j", ["x", "y"])
    with pytest.raises(ValueError, match="--state_sizes: they add up to 4, the policy's vector has 3"):
        Bridge(_FakePolicy(), _FakeTransport(), cfg)


# ------------------------------------------------------------------ CDR encoding against rosbags
ROSBAGS_MESSAGES = {
    m.IMAGE: m.Image(1_700_000_000_123_456_789, "cam0", 2, 3, "rgb8", 9, bytes(range(18))),
    m.JOINT_STATE: m.JointState(5_000_000_001, ["x", "joint_yy"], np.array([1.5, -2.25]), "base"),
    m.JOINT_TRAJECTORY: m.JointTrajectory(
        7_000_000_003, ["x", "y"], np.array([0, 100_000_000, 1_200_000_000]), np.array([[1.0, 2], [3, 4], [5, 6]])
    ),
}


def rosbags_cdr(msg) -> bytes:
    """The CDR bytes of msg according to rosbags (the reference encoder) and its ROS 2 Humble type store."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(stamp_ns, frame_id):
        sec, nsec = divmod(stamp_ns, 10**9)
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
        )

    empty = np.zeros(0, np.float64)
    if isinstance(msg, m.Image):
        name = m.IMAGE
        ros = T[name](header=header(msg.stamp_ns, msg.frame_id), height=msg.height, width=msg.width,
                      encoding=msg.encoding, is_bigendian=0, step=msg.step, data=np.frombuffer(msg.data, np.uint8))  # fmt: skip
    elif isinstance(msg, m.JointState):
        name = m.JOINT_STATE
        ros = T[name](header=header(msg.stamp_ns, msg.frame_id), name=msg.name, position=msg.position,
                      velocity=empty, effort=empty)  # fmt: skip
    else:
        name = m.JOINT_TRAJECTORY
        points = [
            T["trajectory_msgs/msg/JointTrajectoryPoint"](
                positions=q,
                velocities=empty,
                accelerations=empty,
                effort=empty,
                time_from_start=T["builtin_interfaces/msg/Duration"](sec=int(d // 10**9), nanosec=int(d % 10**9)),
            )
            for d, q in zip(msg.time_from_start_ns, msg.positions)
        ]
        ros = T[name](header=header(msg.stamp_ns, msg.frame_id), joint_names=msg.joint_names, points=points)
    return bytes(ts.serialize_cdr(ros, name))


@pytest.mark.parametrize("msg_type", list(ROSBAGS_MESSAGES))
def test_dds_samples_are_rosbags_cdr_and_round_trip(msg_type):
    from dp_jax.transport import dds

    msg = ROSBAGS_MESSAGES[msg_type]
    sample = dds.to_dds(msg)
    assert sample.serialize(use_version_2=False) == rosbags_cdr(msg)
    back = dds.from_dds(type(sample).deserialize(rosbags_cdr(msg)))
    assert back.stamp_ns == msg.stamp_ns
    if msg_type == m.JOINT_TRAJECTORY:
        np.testing.assert_array_equal(back.times_ns, [7_000_000_003, 7_100_000_003, 8_200_000_003])
        np.testing.assert_array_equal(back.positions, msg.positions)


def test_ros_names_and_robot_host_imports():
    import subprocess
    import sys

    from dp_jax.transport import dds

    assert dds.dds_topic_name("/camera/image_raw") == "rt/camera/image_raw"
    assert dds.Image.__idl_typename__ == "sensor_msgs::msg::dds_::Image_"
    assert dds.JointTrajectory.__idl_typename__ == "trajectory_msgs::msg::dds_::JointTrajectory_"
    with pytest.raises(ValueError, match="expected an absolute ROS 2 name"):
        dds.dds_topic_name("camera")
    code = (
        "import sys, dp_jax, dp_jax.bridge, dp_jax.transport; assert 'cyclonedds' not in sys.modules\n"
        "import dp_jax.runtime, dp_jax.transport.dds\n"
        "heavy = {'flax', 'optax', 'orbax', 'gym_pusht', 'pymunk', 'mujoco'} & {k.split('.')[0] for k in sys.modules}\n"
        "assert not heavy, heavy\n"
        "import rclpy"
    )
    r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert "No module named 'rclpy'" in r.stderr  # the import guard's premise: rclpy is absent here
    from dp_jax.transport import make_transport

    with pytest.raises(ValueError, match="--transport=rclpy: rclpy does not import"):
        make_transport("rclpy")
