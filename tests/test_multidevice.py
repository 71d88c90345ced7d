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


@pytest.fixture(scope="module")
def multidevice():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    r = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "multidevice_check.py"), str(SMALL)],
        cwd=ROOT,
        env=dict(env, PYTHONPATH=str(ROOT)),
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
