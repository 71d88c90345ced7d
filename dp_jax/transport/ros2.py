"""ROS 2 topics through rclpy: a node spun on its own thread. Used when a ROS 2 install is sourced.

Thin on purpose (rclpy cannot be installed from PyPI, so this adapter is not exercised by the tests): it only
converts between dp_jax.transport.messages and the ROS 2 message classes; QoS as in dp_jax.transport.dds.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dp_jax.transport import messages as m

NS = 1_000_000_000
ROS_TYPES = {m.IMAGE: Image, m.JOINT_STATE: JointState, m.JOINT_TRAJECTORY: JointTrajectory}


def _stamp(header, stamp_ns: int, frame_id: str) -> None:
    header.stamp.sec, header.stamp.nanosec = divmod(int(stamp_ns), NS)
    header.frame_id = frame_id


def _ns(header) -> int:
    return header.stamp.sec * NS + header.stamp.nanosec


def to_ros(msg):
    if isinstance(msg, m.Image):
        out = Image(height=msg.height, width=msg.width, encoding=msg.encoding, step=msg.step, data=msg.data)
        out.is_bigendian = msg.is_bigendian
    elif isinstance(msg, m.JointState):
        out = JointState(name=list(msg.name), position=[float(x) for x in msg.position])
    else:
        out = JointTrajectory(joint_names=list(msg.joint_names))
        for dt_ns, q in zip(msg.time_from_start_ns, np.asarray(msg.positions, np.float64)):
            sec, nanosec = divmod(int(dt_ns), NS)
            out.points.append(
                JointTrajectoryPoint(positions=list(q), time_from_start=Duration(sec=sec, nanosec=nanosec))
            )
    _stamp(out.header, msg.stamp_ns, msg.frame_id)
    return out


def from_ros(msg):
    if isinstance(msg, Image):
        return m.Image(_ns(msg.header), msg.header.frame_id, msg.height, msg.width, msg.encoding, msg.step,
                       bytes(msg.data), msg.is_bigendian)  # fmt: skip
    if isinstance(msg, JointState):
        return m.JointState(
            _ns(msg.header), list(msg.name), np.asarray(msg.position, np.float64), msg.header.frame_id
        )
    pts = msg.points
    width = len(pts[0].positions) if pts and all(len(p.positions) == len(pts[0].positions) for p in pts) else 0
    return m.JointTrajectory(
        _ns(msg.header), list(msg.joint_names),
        np.array([p.time_from_start.sec * NS + p.time_from_start.nanosec for p in pts], np.int64),
        np.array([p.positions for p in pts], np.float64) if width else np.zeros((len(pts), 0)), msg.header.frame_id,
    )  # fmt: skip


class RclpyTransport:
    def __init__(self, node_name: str, domain_id: int = 0):
        self._context = rclpy.Context()
        rclpy.init(context=self._context, domain_id=domain_id)
        self._node = rclpy.create_node(node_name, context=self._context)
        self._executor = MultiThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def publisher(self, topic: str, msg_type: str, reliable: bool = True) -> Callable[[object], None]:
        pub = self._node.create_publisher(ROS_TYPES[msg_type], topic, _qos(reliable))
        return lambda msg: pub.publish(to_ros(msg))

    def subscribe(self, topic: str, msg_type: str, callback: Callable[[object], None], reliable: bool = False):
        self._node.create_subscription(
            ROS_TYPES[msg_type], topic, lambda msg: callback(from_ros(msg)), _qos(reliable)
        )

    def close(self) -> None:
        self._executor.shutdown()
        self._node.destroy_node()
        rclpy.shutdown(context=self._context)


def _qos(reliable: bool) -> QoSProfile:
    policy = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(depth=10, reliability=policy)
