"""ROS 2 topics over CycloneDDS directly, without ROS 2: the conventions rmw_cyclonedds_cpp uses on the wire.

* topic ``/camera/image_raw`` is the DDS topic ``rt/camera/image_raw``;
* message ``sensor_msgs/msg/Image`` is the DDS type ``sensor_msgs::msg::dds_::Image_`` (nested types likewise:
  ``std_msgs::msg::dds_::Header_``, ``builtin_interfaces::msg::dds_::Time_``);
* samples are plain (XCDR1) CDR, little-endian, encapsulation header ``00 01 00 00``, the same bytes as
  ``rosbags.typesys`` ``serialize_cdr`` (tests/test_bridge_dds.py checks it on received traffic); the writer pads
  the payload to a multiple of 4 bytes as RTPS requires.

Writers are reliable, keep-last 10 (ROS 2's default QoS); readers are best-effort keep-last 10 unless asked to be
reliable (so that they also match best-effort camera drivers).
"""

# No `from __future__ import annotations`: cyclonedds resolves the field annotations at run time.
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from cyclonedds.core import Listener
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t
from cyclonedds.internal import InvalidSample
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from dp_jax.transport import messages as m

NS = 1_000_000_000


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: t.uint32
    width: t.uint32
    encoding: str
    is_bigendian: t.uint8
    step: t.uint32
    data: t.sequence[t.uint8]  # filled from / read into bytes


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: t.sequence[str]
    position: t.sequence[t.float64]
    velocity: t.sequence[t.float64]
    effort: t.sequence[t.float64]


@dataclass
class JointTrajectoryPoint(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectoryPoint_"):
    positions: t.sequence[t.float64]
    velocities: t.sequence[t.float64]
    accelerations: t.sequence[t.float64]
    effort: t.sequence[t.float64]
    time_from_start: Duration


@dataclass
class JointTrajectory(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectory_"):
    header: Header
    joint_names: t.sequence[str]
    points: t.sequence[JointTrajectoryPoint]


def _header(stamp_ns: int, frame_id: str) -> Header:
    sec, nanosec = divmod(int(stamp_ns), NS)
    return Header(Time(sec, nanosec), frame_id)


def _stamp_ns(header: Header) -> int:
    return header.stamp.sec * NS + header.stamp.nanosec


def to_dds(msg):
    """A dp_jax.transport.messages message -> its CycloneDDS sample."""
    if isinstance(msg, m.Image):
        h = _header(msg.stamp_ns, msg.frame_id)
        return Image(h, msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step, bytes(msg.data))
    if isinstance(msg, m.JointState):
        position = [float(x) for x in np.asarray(msg.position, np.float64)]
        return JointState(_header(msg.stamp_ns, msg.frame_id), list(msg.name), position, [], [])
    if isinstance(msg, m.JointTrajectory):
        points = []
        for dt_ns, q in zip(np.asarray(msg.time_from_start_ns, np.int64), np.asarray(msg.positions, np.float64)):
            sec, nanosec = divmod(int(dt_ns), NS)
            points.append(JointTrajectoryPoint([float(x) for x in q], [], [], [], Duration(sec, nanosec)))
        return JointTrajectory(_header(msg.stamp_ns, msg.frame_id), list(msg.joint_names), points)
    raise TypeError(f"no DDS type for {type(msg).__name__}")


def from_dds(sample):
    """A CycloneDDS sample -> the dp_jax.transport.messages message."""
    if isinstance(sample, Image):
        h = sample.header
        return m.Image(
            _stamp_ns(h), h.frame_id, sample.height, sample.width, sample.encoding, sample.step,
            bytes(sample.data), sample.is_bigendian,
        )  # fmt: skip
    if isinstance(sample, JointState):
        return m.JointState(
            _stamp_ns(sample.header), list(sample.name), np.asarray(sample.position, np.float64),
            sample.header.frame_id,
        )  # fmt: skip
    if isinstance(sample, JointTrajectory):
        pts = sample.points
        dims = {len(p.positions) for p in pts}
        width = dims.pop() if len(dims) == 1 else 0  # ragged points -> (T, 0): refused by the size checks
        positions = np.array([p.positions for p in pts], np.float64) if width else np.zeros((len(pts), 0))
        return m.JointTrajectory(
            _stamp_ns(sample.header), list(sample.joint_names),
            np.array([p.time_from_start.sec * NS + p.time_from_start.nanosec for p in pts], np.int64),
            positions, sample.header.frame_id,
        )  # fmt: skip
    raise TypeError(f"not a known DDS sample: {type(sample).__name__}")


DDS_TYPES = {m.IMAGE: Image, m.JOINT_STATE: JointState, m.JOINT_TRAJECTORY: JointTrajectory}


def dds_topic_name(topic: str) -> str:
    """ROS 2 topic name -> DDS topic name: '/camera/image_raw' -> 'rt/camera/image_raw'."""
    if not topic.startswith("/") or topic.endswith("/") or "//" in topic:
        raise ValueError(f"topic {topic!r}: expected an absolute ROS 2 name such as /camera/image_raw")
    return "rt" + topic


def _qos(reliable: bool) -> Qos:
    reliability = Policy.Reliability.Reliable(max_blocking_time=0) if reliable else Policy.Reliability.BestEffort
    return Qos(
        reliability,
        Policy.Durability.Volatile,
        Policy.History.KeepLast(10),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


class _Forward(Listener):
    def __init__(self, callback):
        super().__init__()
        self._callback = callback

    def on_data_available(self, reader):
        for sample in reader.take(16):
            if not isinstance(sample, InvalidSample):  # a writer went away: no data, only an instance state
                self._callback(from_dds(sample))


class DdsTransport:
    """One DDS participant on domain_id; see the module docstring for names, encoding and QoS."""

    def __init__(self, domain_id: int = 0):
        self._participant = DomainParticipant(domain_id)
        self._topics: dict[str, Topic] = {}
        self._entities: list = []
        self._lock = threading.Lock()

    def _topic(self, topic: str, msg_type: str) -> Topic:
        if msg_type not in DDS_TYPES:
            raise ValueError(f"topic {topic}: unsupported message type {msg_type!r}")
        with self._lock:
            if topic not in self._topics:
                self._topics[topic] = Topic(self._participant, dds_topic_name(topic), DDS_TYPES[msg_type])
            return self._topics[topic]

    def publisher(self, topic: str, msg_type: str, reliable: bool = True) -> Callable[[object], None]:
        writer = DataWriter(self._participant, self._topic(topic, msg_type), _qos(reliable))
        self._entities.append(writer)
        return lambda msg: writer.write(to_dds(msg))

    def subscribe(self, topic: str, msg_type: str, callback: Callable[[object], None], reliable: bool = False):
        listener = _Forward(callback)
        reader = DataReader(self._participant, self._topic(topic, msg_type), _qos(reliable), listener=listener)
        self._entities.append((reader, listener))

    def close(self) -> None:
        """Drops the readers first (their listeners stop), then the participant."""
        self._entities.clear()
        self._topics.clear()
        self._participant = None
