"""Transport-independent ROS 2 messages: the three the bridge and the simulated robot exchange.

Stamps are integer nanoseconds since the UNIX epoch (ROS 2 system time); on the wire they become
builtin_interfaces/Time (int32 sec, uint32 nanosec). Field meanings follow the ROS 2 message definitions:

* ``sensor_msgs/msg/Image``: a camera frame; ``data`` holds ``height * step`` bytes, rgb8 frames are (H, W, 3).
* ``sensor_msgs/msg/JointState``: only ``name`` and ``position`` are used (velocity and effort go out empty).
* ``trajectory_msgs/msg/JointTrajectory``: the action chunk. ``header.stamp`` is the observation time (the
  stamp of the camera frame the chunk was computed from); point i carries one action in ``positions`` and
  ``time_from_start`` = its execution time minus ``header.stamp``. A trajectory with no points means "stop and
  hold the current position" (what ros2_control's joint_trajectory_controller does with an empty trajectory).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IMAGE = "sensor_msgs/msg/Image"
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"


@dataclass
class Image:
    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    step: int  # bytes per row
    data: bytes
    is_bigendian: int = 0

    def to_array(self) -> np.ndarray:
        """(H, W, 3) uint8 view of an rgb8/bgr8 frame (no channel reordering)."""
        return np.frombuffer(self.data, np.uint8).reshape(self.height, self.width, 3)

    @classmethod
    def from_array(cls, stamp_ns: int, pixels: np.ndarray, frame_id: str = "camera") -> Image:
        """(H, W, 3) uint8 -> rgb8 Image."""
        h, w, _ = pixels.shape
        return cls(stamp_ns, frame_id, h, w, "rgb8", 3 * w, np.ascontiguousarray(pixels, np.uint8).tobytes())


@dataclass
class JointState:
    stamp_ns: int
    name: list[str]
    position: np.ndarray  # (N,) float64
    frame_id: str = ""


@dataclass
class JointTrajectory:
    stamp_ns: int
    joint_names: list[str]
    time_from_start_ns: np.ndarray  # (T,) int64, execution time of each point minus stamp_ns
    positions: np.ndarray  # (T, D) float64
    frame_id: str = ""

    @property
    def times_ns(self) -> np.ndarray:
        """(T,) int64 absolute execution time of each point."""
        return self.stamp_ns + np.asarray(self.time_from_start_ns, np.int64)
