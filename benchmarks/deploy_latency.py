r"""Receive -> publish latency of the robot bridge on loopback DDS, against the simulated Push-T robot.

  python benchmarks/deploy_latency.py --policy=policy/ [--cycles=300] [--control_hz=10] \
      [--out=benchmarks/results/deploy_latency.json]

Runs `dp_jax.bridge.Bridge` in this process (policy on JAX's default device) and `tools/sim_robot.py` in a
subprocess, both on CycloneDDS over localhost unicast, for --cycles published chunks. Latency per cycle: arrival of
the camera frame at the bridge -> the action chunk handed to the transport (observation assembly, policy call,
clipping, CDR encoding, DDS write). Writes device, jax_version, commit, date and p50/p99 in ms under
cpu_loopback_* or gpu_loopback_* by the device the policy ran on; the other pair is null (the recorded CPU run
leaves the GPU figures to a run on a GPU, written with another --out).
"""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from absl import app, flags

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dp_jax import cli

LOOPBACK = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>32</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
)

flags.DEFINE_string("policy", None, "Exported policy directory (python -m dp_jax.export).")
flags.DEFINE_integer("cycles", 300, "Published chunks to measure (at least 300 for the recorded figures).")
flags.DEFINE_float("control_hz", 10.0, "Control rate of the bridge and the simulated robot.")
flags.DEFINE_integer("domain_id", 150, "DDS domain for the run.")
flags.DEFINE_string("note", "", "What the policy is (recorded with the figures).")
flags.DEFINE_string("out", str(ROOT / "benchmarks/results/deploy_latency.json"), "Result JSON.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    f = flags.FLAGS
    if not f.policy:
        raise app.UsageError("--policy is required")
    if f.cycles < 1:
        raise ValueError("--cycles must be positive")
    os.environ["CYCLONEDDS_URI"] = LOOPBACK
    import jax

    from dp_jax.bridge import Bridge, BridgeConfig, write_json
    from dp_jax.runtime import ExportedPolicy
    from dp_jax.transport.dds import DdsTransport

    policy = ExportedPolicy(f.policy)
    transport = DdsTransport(f.domain_id)
    cfg = BridgeConfig(["/camera/image_raw"], ["/pusht/block_keypoints", "/joint_states"], [18, 2],
                       "/joint_states", ["x", "y"], control_hz=f.control_hz)  # fmt: skip
    bridge = Bridge(policy, transport, cfg)
    bridge.warm_up()
    bridge.start()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(ROOT / "tools/sim_robot.py"), "--transport=dds", f"--domain_id={f.domain_id}",
               f"--control_hz={f.control_hz}", f"--max_steps={f.cycles + 10}", f"--out={tmp}/robot.json"]  # fmt: skip
        try:
            r = subprocess.run(
                cmd, check=False, capture_output=True, text=True, timeout=f.cycles / f.control_hz + 120
            )
        finally:
            summary = bridge.stop()
            transport.close()
        if r.returncode != 0:
            raise ValueError(f"tools/sim_robot.py failed: {r.stderr.strip().splitlines()[-1]}")
    if summary["chunks_published"] < f.cycles:
        raise ValueError(f"only {summary['chunks_published']} chunks published, fewer than --cycles={f.cycles}")
    dev = jax.devices()[0]
    on_gpu = dev.platform == "gpu"
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], check=False,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    result = {
        "device": f"{dev.platform}: {dev.device_kind} ({os.cpu_count()} CPU cores visible)",
        "jax_version": jax.__version__,
        "commit": commit,
        "date": datetime.date.today().isoformat(),
        "policy": {k: policy.manifest[k] for k in ("task", "sampler", "num_inference_steps", "n_action_steps")},
        "note": f.note,
        "control_hz": f.control_hz,
        "cycles": summary["chunks_published"],
        "dropped_actions": summary["dropped_actions"],
        "policy_call_p50_ms": summary["policy_p50_ms"],
    }
    key = "gpu_loopback" if on_gpu else "cpu_loopback"
    result[f"{key}_p50_ms"] = round(summary["latency_p50_ms"], 3)
    result[f"{key}_p99_ms"] = round(summary["latency_p99_ms"], 3)
    for k in ("cpu_loopback_p50_ms", "cpu_loopback_p99_ms", "gpu_loopback_p50_ms", "gpu_loopback_p99_ms"):
        result.setdefault(k, None)
    write_json(f.out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    cli.run(main)
