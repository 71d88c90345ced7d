"""Pure functions behind the robot bridge: observation alignment, action timing, tail replacement, safety.

Times are integer nanoseconds (int64): message stamps on the ROS 2 system clock, or time.monotonic_ns for
arrival times. Actions are (T, D) float arrays in the policy's action units (Push-T: pixels). No I/O here;
`dp_jax.bridge` and `tools/sim_robot.py` call these and tests/test_bridge.py checks them by hand.
"""

from __future__ import annotations

import numpy as np


def obs_stamps(anchor_ns: int, n_obs_steps: int, dt_ns: int) -> np.ndarray:
    """(To,) int64 stamps one control period apart ending at the anchor (the latest camera frame's stamp)."""
    return int(anchor_ns) - dt_ns * np.arange(n_obs_steps - 1, -1, -1, dtype=np.int64)


def align_indices(sample_stamps: np.ndarray, query_stamps: np.ndarray) -> np.ndarray:
    """For each query stamp, the index of the last sample stamped at or before it; -1 where there is none.

    sample_stamps (N,) int64 ascending; query_stamps (To,) int64 -> (To,) int64 indices into the samples.
    """
    return np.searchsorted(np.asarray(sample_stamps, np.int64), query_stamps, side="right") - 1


def action_times(obs_ns: int, n_actions: int, dt_ns: int) -> np.ndarray:
    """(Ta,) int64 execution time of each action of a chunk: obs time + i * dt, i = 0..Ta-1."""
    return int(obs_ns) + dt_ns * np.arange(n_actions, dtype=np.int64)


def drop_past(times: np.ndarray, actions: np.ndarray, now_ns: int, lead_ns: int = 0):
    """Keeps the actions due later than now + lead (lead: the time publishing and delivery take).

    times (T,) int64, actions (T, D) -> (times (K,), actions (K, D), number dropped T - K).
    """
    keep = np.asarray(times) > int(now_ns) + int(lead_ns)
    return times[keep], actions[keep], int((~keep).sum())


def replace_tail(times: np.ndarray, actions: np.ndarray, new_times: np.ndarray, new_actions: np.ndarray):
    """A new chunk replaces the part of the schedule from its first action's time on.

    Scheduled (times (N,), actions (N, D)) and new (M,), (M, D), M >= 1 -> merged (K,), (K, D): the scheduled
    actions due strictly before new_times[0], then the new chunk.
    """
    keep = np.asarray(times) < new_times[0]
    return np.concatenate([times[keep], new_times]), np.concatenate([actions[keep], new_actions])


def due_index(times: np.ndarray, now_ns: int, last_executed_ns: int) -> int:
    """Index of the latest scheduled action due by now and not yet executed (last_executed < t <= now); -1 if
    none. Older due actions are skipped: a robot executes the newest target it is late for, once."""
    times = np.asarray(times)
    hits = np.flatnonzero((times > last_executed_ns) & (times <= now_ns))
    return int(hits[-1]) if hits.size else -1


def clip_actions(actions: np.ndarray, prev: np.ndarray, low: np.ndarray, high: np.ndarray, max_step: float):
    """Limits each action's change from the one before to max_step per axis, then clips it to [low, high].

    actions (T, D), prev (D,) the command in force before the first action (same units), low / high (D,) the
    workspace box, max_step > 0 in action units per action -> (T, D) float64. Sequential: a clipped action is
    the reference for the next one.
    """
    out = np.empty(np.shape(actions), np.float64)
    ref = np.asarray(prev, np.float64)
    for i, a in enumerate(np.asarray(actions, np.float64)):
        ref = np.clip(ref + np.clip(a - ref, -max_step, max_step), low, high)
        out[i] = ref
    return out


def stale_streams(last_arrival_ns: dict[str, int | None], now_ns: int, timeout_ns: int) -> list[str]:
    """Names of the streams with no message yet (None) or none within timeout_ns of now (arrival clock)."""
    return [k for k, t in last_arrival_ns.items() if t is None or now_ns - t > timeout_ns]


def vector_problem(values: np.ndarray, expected_size: int) -> str | None:
    """Why a received vector must be refused (wrong size, NaN or infinite entries), or None if it is fine."""
    values = np.asarray(values)
    if values.shape != (expected_size,):
        return f"size {values.size}, expected {expected_size}"
    if not np.isfinite(values).all():
        return "non-finite values (NaN or inf)"
    return None


def image_problem(height: int, width: int, encoding: str, step: int, n_bytes: int, shape=None) -> str | None:
    """Why a received sensor_msgs/Image must be refused, or None. shape: (H, W, 3) the policy expects, if any."""
    if encoding != "rgb8":
        return f"encoding {encoding!r}, expected 'rgb8'"
    if step != 3 * width or n_bytes != height * step or height * width == 0:
        return f"{n_bytes} bytes for {height}x{width} (step {step}), expected {height * width * 3}"
    if shape is not None and (height, width, 3) != tuple(shape):
        return f"frame {height}x{width}, the policy expects {shape[0]}x{shape[1]}"
    return None


def latency_summary(latencies_ms) -> dict:
    """p50 / p99 / max of per-cycle latencies in milliseconds (None when there were no cycles)."""
    x = np.asarray(latencies_ms, np.float64)
    if x.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    return {
        "p50_ms": float(np.percentile(x, 50)),
        "p99_ms": float(np.percentile(x, 99)),
        "max_ms": float(x.max()),
    }
