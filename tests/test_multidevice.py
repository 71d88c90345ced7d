"""Data parallelism on 8 simulated CPU devices: the same loss curve on 1 and 8 devices (replicated or FSDP),
and a checkpoint written from 8 devices restores on 1 and 4. Multi-process start-up from environment variables."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dp_jax import distributed

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / ".." / "shared" / "data" / "pusht" / "pusht_small.zarr"
EIGHT_CPU_DEVICES = dict(
    os.environ,
    XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8".strip(),
    JAX_PLATFORMS="cpu",
)


@pytest.fixture(scope="module")
def multidevice():
    r = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "multidevice_check.py"), str(SMALL)],
        cwd=ROOT,
        env=dict(EIGHT_CPU_DEVICES, PYTHONPATH=str(ROOT)),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.shared_data
def test_loss_curve_does_not_depend_on_device_count(multidevice):
    assert multidevice["devices"] == 8
    one = np.asarray(multidevice["loss_1"])
    assert one.shape == (12,) and np.all(np.isfinite(one))
    for name in ("8", "8_fsdp"):
        np.testing.assert_allclose(multidevice[f"loss_{name}"], one, rtol=2e-4, err_msg=name)
    assert multidevice["param_devices_8"] == 8 and multidevice["param_devices_1"] == 1


@pytest.mark.shared_data
def test_fsdp_shards_the_large_leaves_only(multidevice):
    assert multidevice["sharded_leaves_8"] == 0 and multidevice["sharded_leaves_1"] == 0
    assert multidevice["sharded_leaves_8_fsdp"] > 0


@pytest.mark.shared_data
def test_checkpoint_from_8_devices_restores_on_1_and_4(multidevice):
    for n in (1, 4):
        assert multidevice[f"restored_on_{n}_equal"], n
        assert multidevice[f"restored_on_{n}_devices"] == n


def test_distributed_args_from_environment():
    assert distributed.initialize_args({}) is None
    assert distributed.initialize_args({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is None
    assert distributed.initialize_args({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"}) == {}
    explicit = {"DP_JAX_COORDINATOR": "10.0.0.1:1234", "DP_JAX_NUM_PROCESSES": "2", "DP_JAX_PROCESS_ID": "1"}
    assert distributed.initialize_args(explicit) == {
        "coordinator_address": "10.0.0.1:1234",
        "num_processes": 2,
        "process_id": 1,
    }


@pytest.mark.parametrize(
    "environ, message",
    [
        ({"DP_JAX_COORDINATOR": "h:1"}, "DP_JAX_NUM_PROCESSES"),
        (
            {"DP_JAX_COORDINATOR": "h:1", "DP_JAX_NUM_PROCESSES": "2", "DP_JAX_PROCESS_ID": "2"},
            "DP_JAX_PROCESS_ID=2",
        ),
        ({"DP_JAX_COORDINATOR": "h", "DP_JAX_NUM_PROCESSES": "2", "DP_JAX_PROCESS_ID": "0"}, "host:port"),
        ({"DP_JAX_COORDINATOR": "h:1", "DP_JAX_NUM_PROCESSES": "two", "DP_JAX_PROCESS_ID": "0"}, "integers"),
    ],
)
def test_distributed_args_errors_name_the_variable(environ, message):
    with pytest.raises(ValueError, match=message):
        distributed.initialize_args(environ)


@pytest.mark.shared_data
def test_throughput_scaling_over_device_counts(tmp_path):
    """benchmarks/train_throughput.py --gpus on 8 simulated devices: one row per count that exists, the config's
    batch on each device, and the scaling efficiency recomputed here from the rows."""
    out = tmp_path / "scaling.json"
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "train_throughput.py"),
            f"--dataset_dir={SMALL.parent}",
            "--variants=smoke",
            "--dtypes=float32",
            "--gpus=8,1,16",
            "--calls=1",
            "--steps_per_call=2",
            "--commit=abc1234",
            f"--out={out}",
        ],
        check=False,
        cwd=ROOT,
        env=EIGHT_CPU_DEVICES,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "--gpus: leaving out [16]: only 8 devices" in r.stdout
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert [row["n_devices"] for row in rows] == [1, 8]
    assert [row["batch_size"] for row in rows] == [16, 128]  # the smoke config's 16 per device
    for row in rows:
        np.testing.assert_allclose(row["samples_per_s"], row["batch_size"] * 1e3 / row["ms_per_step"], rtol=1e-9)
    sps = {row["n_devices"]: row["samples_per_s"] for row in rows}
    entry = result["scaling"]["smoke_float32"]
    assert entry["samples_per_s"] == {str(n): v for n, v in sps.items()}
    np.testing.assert_allclose(entry["scaling_efficiency"], sps[8] / (8 * sps[1]), rtol=1e-12)
    assert result["scaling_efficiency"] == entry["scaling_efficiency"]
    assert result["max_gpus"] == 8 and result["commit"] == "abc1234"


def test_throughput_rejects_bad_device_counts():
    for arg, message in (
        ("--gpus=two", "--gpus=two: not a list of device counts"),
        ("--gpus=0,1", ">= 1 (got 0)"),
    ):
        r = subprocess.run(
            [sys.executable, str(ROOT / "benchmarks" / "train_throughput.py"), arg, "--variants=smoke"],
            check=False,
            cwd=ROOT,
            env=dict(os.environ, JAX_PLATFORMS="cpu"),
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode != 0 and message in r.stderr + r.stdout, (arg, r.stderr[-2000:])
