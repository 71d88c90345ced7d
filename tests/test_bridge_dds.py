"""The bridge over real DDS traffic on loopback, in two processes: wire bytes, a Push-T episode, faults.

Every run is bounded: subprocesses have timeouts, the simulated robot stops after a fixed number of steps.
CycloneDDS is configured for localhost unicast (no multicast needed) on a domain of this process's own.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cyclonedds", reason="the robot extra (pip install -e '.[robot]')")

from configs import pusht
from dp_jax.bridge import Bridge, BridgeConfig
from dp_jax.export import export_policy
from dp_jax.runtime import ExportedPolicy
from tests.test_bridge import ROSBAGS_MESSAGES, rosbags_cdr

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>32</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
)
DOMAIN = 100 + os.getpid() % 100  # apart from other test runs on the machine

# Wall-clock deadlines over DDS: run alone (`-m realtime -n 0`), not beside the other worker's XLA compilation, which
# under xdist on 2 cores delayed a delivery past its 10 ms lead.
pytestmark = pytest.mark.realtime


@pytest.fixture(scope="module", autouse=True)
def quiet_machine():
    """The wall-clock tests start once the machine has settled: 2 s in which no 1 ms sleep overran by 5 ms (60 s at
    most). Twice in session 45's three fresh-clone CI runs, the full-episode test started right after the two-worker
    suite and a delivery arrived after its due time, 20 ms lead or 10; it passed in every later run on its own."""
    start = quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < 2.0 and time.monotonic() - start < 60.0:
        t0 = time.monotonic()
        time.sleep(0.001)
        if time.monotonic() - t0 > 0.006:
            quiet_since = time.monotonic()


@pytest.fixture(scope="module", autouse=True)
def loopback_dds():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CYCLONEDDS_URI", LOOPBACK)
        yield


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """An exported tiny Push-T keypoint U-Net (To 2, Ta 8) with random weights, compiled once.

    The weights are drawn directly (no jitted init: that compile alone takes ~20 s on a 2-core CPU); what is
    tested is the plumbing, not the policy.
    """
    import jax

    from dp_jax import checkpoint, normalizer, training
    from dp_jax.policy import DiffusionPolicy

    config = pusht.get_config("smoke")
    config.policy.unet.down_dims = (16, 32)
    config.policy.unet.diffusion_step_embed_dim = 16
    rng = np.random.default_rng(0)
    stats = {"obs": normalizer.fit_limits(rng.uniform(0, 512, (50, 20))),
             "action": normalizer.fit_limits(rng.uniform(0, 512, (50, 2)))}  # fmt: skip
    net = DiffusionPolicy.from_config(config, stats, action_dim=2)
    example = {"obs": np.zeros((1, config.n_obs_steps, 20), np.float32)}
    optimizer = training.make_optimizer(config)
    abstract = jax.eval_shape(lambda r: training.create_train_state(net, optimizer, r, example), jax.random.key(0))
    state = jax.tree.map(
        lambda s: (rng.normal(0, 0.05, s.shape) if np.issubdtype(s.dtype, np.floating) else np.zeros(s.shape))
        .astype(s.dtype), abstract,
    )  # fmt: skip
    workdir = tmp_path_factory.mktemp("run")
    meta = {"stats": normalizer.stats_to_json(stats), "obs_shapes": {"obs": [20]}, "obs_dtypes": {"obs": "float32"},
            "action_dim": 2}  # fmt: skip
    ckpt = checkpoint.Checkpointer(workdir)
    ckpt.save(1, state, json.loads(config.to_json_best_effort()), meta)
    ckpt.close()
    p = ExportedPolicy(export_policy(workdir, tmp_path_factory.mktemp("export") / "policy", platforms=("cpu",)))
    p(example, np.zeros(2, np.uint32))  # compile here, not inside a timed episode
    return p


def test_wire_bytes_from_another_process_are_rosbags_cdr():
    """A subprocess publishes through DdsTransport; the raw samples read here equal rosbags' serialization."""
    from cyclonedds._clayer import ddspy_take  # the serialized sample as received
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from dp_jax.transport import dds

    participant = DomainParticipant(DOMAIN)
    readers = {
        t: DataReader(participant, Topic(participant, f"rt/test/{i}", dds.DDS_TYPES[t]), dds._qos(True))
        for i, t in enumerate(ROSBAGS_MESSAGES)
    }
    script = f"""
import time
from dp_jax.transport import dds
from tests.test_bridge import ROSBAGS_MESSAGES
tr = dds.DdsTransport({DOMAIN})
pubs = [(tr.publisher(f"/test/{{i}}", t), ROSBAGS_MESSAGES[t]) for i, t in enumerate(ROSBAGS_MESSAGES)]
for _ in range(40):
    for pub, msg in pubs:
        pub(msg)
    time.sleep(0.05)
"""
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=dict(os.environ))
    got = {}
    try:
        deadline = time.monotonic() + 20
        while len(got) < len(readers) and time.monotonic() < deadline:
            for t, r in readers.items():
                for data, info in ddspy_take(r._ref, 0xFFFF, 1) or []:
                    if info.valid_data:
                        got.setdefault(t, data)
            time.sleep(0.02)
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert set(got) == set(readers), f"received only {sorted(got)}"
    for t, data in got.items():
        want = rosbags_cdr(ROSBAGS_MESSAGES[t])
        # the DDS payload is the CDR stream padded with zeros to a multiple of 4 (RTPS serialized payload)
        assert data[: len(want)] == want and data[len(want) :] == b"\0" * (-len(want) % 4), t


class SlowPolicy:
    """The exported policy, taking delay_s longer per call (a policy slower than a control period)."""

    def __init__(self, policy, delay_s):
        self._policy, self._delay = policy, delay_s
        self.obs_spec, self.n_obs_steps, self.manifest = policy.obs_spec, policy.n_obs_steps, policy.manifest

    def __call__(self, obs, key_data):
        time.sleep(self._delay)
        return self._policy(obs, key_data)


def run_episode(policy, tmp_path, robot_flags, stale_ms=300.0, control_hz=10):
    """Bridge here (its threads), simulated Push-T robot in a subprocess, both at control_hz; returns (bridge,
    robot) summaries. The bridge drops actions due within 20 ms of publishing (its default is 10): in a
    fresh-clone CI run just after the two-worker suite, one 30 Hz delivery took longer than 10 ms (session 45)."""
    from dp_jax.transport.dds import DdsTransport

    transport = DdsTransport(DOMAIN)
    cfg = BridgeConfig(["/camera/image_raw"], ["/pusht/block_keypoints", "/joint_states"], [18, 2],
                       "/joint_states", ["x", "y"], control_hz=control_hz, stale_ms=stale_ms, lead_ms=20)  # fmt: skip
    bridge = Bridge(policy, transport, cfg)
    bridge.warm_up()
    bridge.start()
    out = tmp_path / "robot.json"
    cmd = [sys.executable, "tools/sim_robot.py", "--transport=dds", f"--domain_id={DOMAIN}", f"--out={out}",
           f"--control_hz={control_hz}", "--start_timeout_s=20", *robot_flags]  # fmt: skip
    try:
        r = subprocess.run(
            cmd, cwd=ROOT, env=dict(os.environ), check=False, capture_output=True, text=True, timeout=60
        )
    finally:
        summary = bridge.stop()
        transport.close()
    assert r.returncode == 0, r.stderr[-2000:]
    return summary, json.loads(out.read_text())


def assert_timely(robot):
    """Every received point arrived before it was due; executed actions are in time order, at their ticks."""
    for chunk in robot["received"]:
        late_ms = [(chunk["arrival_ns"] - t) / 1e6 for t in chunk["times_ns"] if t <= chunk["arrival_ns"]]
        assert not late_ms, f"points arrived {late_ms} ms after they were due (stamp {chunk['stamp_ns']})"
    due = [e["due_ns"] for e in robot["executed"]]
    assert due == sorted(set(due))
    assert all(abs(e["exec_ns"] - e["due_ns"]) <= 50_000_000 for e in robot["executed"])  # within 50 ms


def test_bridge_drives_a_full_pusht_episode(policy, tmp_path):
    """All 300 steps of a Push-T episode (the untrained policy never succeeds), at 30 Hz to keep CI short."""
    bridge, robot = run_episode(policy, tmp_path, ["--max_steps=300", "--seed=100001"], control_hz=30)
    assert robot["steps"] == 300 and 0.0 <= robot["max_reward"] <= 1.0
    assert_timely(robot)
    assert len(robot["executed"]) >= 290  # one policy action per tick, give or take start-up
    assert not any(len(c["times_ns"]) == 0 for c in robot["received"])  # no watchdog hold during the episode
    assert bridge["chunks_published"] >= 290 and bridge["latency_p50_ms"] < 33
    assert bridge["rejected_messages"] == {"/camera/image_raw": 0, "/pusht/block_keypoints": 0, "/joint_states": 0}


def test_nan_state_is_refused_and_camera_loss_holds(policy, tmp_path):
    bridge, robot = run_episode(policy, tmp_path, ["--max_steps=35", "--nan_state_at=8", "--stop_camera_after=20"])
    assert bridge["rejected_messages"]["/joint_states"] == 1
    assert bridge["watchdog_events"] == 1 and bridge["holds_published"] == 1
    holds = [i for i, c in enumerate(robot["received"]) if len(c["times_ns"]) == 0]
    assert len(holds) == 1
    hold_at = robot["received"][holds[0]]["arrival_ns"]
    assert holds[0] == len(robot["received"]) - 1  # nothing published after the hold
    assert not any(e["exec_ns"] > hold_at for e in robot["executed"])  # the robot held: no policy action ran
    assert robot["steps"] == 35 and len(robot["executed"]) >= 8  # it ran on the policy before the loss
    assert_timely(robot)


def test_policy_slower_than_a_period_drops_late_actions(policy, tmp_path):
    bridge, robot = run_episode(SlowPolicy(policy, 0.15), tmp_path, ["--max_steps=20"])
    # obs time t: actions at t and t + 100 ms are past when a 150 ms call returns; t + 200 ms onwards go out
    assert bridge["chunks_published"] >= 5
    assert bridge["dropped_actions"] >= 2 * bridge["chunks_published"]
    assert all(min(c["times_ns"]) - c["stamp_ns"] >= 200_000_000 for c in robot["received"] if c["times_ns"])
    assert_timely(robot)
    assert len(robot["executed"]) >= 10
