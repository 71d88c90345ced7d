"""How the bridge and the simulated robot talk ROS 2: a small interface and two implementations.

* ``rclpy`` (``dp_jax.transport.ros2``): a regular ROS 2 node, used when ``rclpy`` imports (a sourced ROS 2 install).
* ``dds`` (``dp_jax.transport.dds``): direct DDS with CycloneDDS (PyPI ``cyclonedds``) under ROS 2's conventions
  (topic ``rt/<name>``, type ``<pkg>::msg::dds_::<Msg>_``, XCDR1 little-endian), so ROS 2 nodes on the same
  domain see the topics without ROS 2 installed here.

Messages are the plain classes of ``dp_jax.transport.messages``. Subscriber callbacks run on the transport's own
threads. Neither implementation is imported by ``import dp_jax``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from typing import Protocol

KINDS = ("auto", "rclpy", "dds")


class Transport(Protocol):
    def publisher(self, topic: str, msg_type: str, reliable: bool = True) -> Callable[[object], None]:
        """Returns publish(msg) for a ROS 2 topic name ('/camera/image_raw') and type (messages.IMAGE, ...)."""

    def subscribe(self, topic: str, msg_type: str, callback: Callable[[object], None], reliable: bool = False):
        """Calls callback(msg) for every message; best-effort (reliable=False) also matches reliable writers."""

    def close(self) -> None: ...


def make_transport(kind: str = "auto", domain_id: int = 0, node_name: str = "dp_jax") -> Transport:
    """kind 'auto' picks rclpy when it imports, else dds. Raises ValueError naming --transport if unavailable."""
    if kind not in KINDS:
        raise ValueError(f"--transport must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "auto":
        kind = "rclpy" if importlib.util.find_spec("rclpy") is not None else "dds"
    if kind == "rclpy":
        if importlib.util.find_spec("rclpy") is None:
            raise ValueError("--transport=rclpy: rclpy does not import (source a ROS 2 install, or use dds)")
        from dp_jax.transport.ros2 import RclpyTransport

        return RclpyTransport(node_name, domain_id)
    if importlib.util.find_spec("cyclonedds") is None:
        raise ValueError("--transport=dds: cyclonedds is not installed (pip install 'dp-jax[robot]')")
    from dp_jax.transport.dds import DdsTransport

    return DdsTransport(domain_id)
