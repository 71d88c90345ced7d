"""Exported policies: same actions as the in-process policy in a fresh process without model code; bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from configs import pusht
from dp_jax.export import export_policy
from dp_jax.runtime import ArtifactError, ExportedPolicy

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, write_untrained_checkpoint):
    """A checkpoint of an untrained smoke policy (training is not what this tests)."""
    return write_untrained_checkpoint(tmp_path_factory.mktemp("run"), pusht.get_config("smoke"), steps=(7,))


@pytest.fixture(scope="module")
def workdir_bf16(tmp_path_factory, write_untrained_checkpoint):
    config = pusht.get_config("smoke")
    config.policy.compute_dtype = "bfloat16"
    return write_untrained_checkpoint(tmp_path_factory.mktemp("run_bf16"), config, steps=(7,))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_exported_policy_matches_in_process_bitwise_without_model_code(dtype, request, tmp_path):
    """bfloat16: the function takes its kernels in bf16 (cast once at load instead of at every denoising step)."""
    workdir = request.getfixturevalue("workdir" if dtype == "float32" else "workdir_bf16")
    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu", "cuda"))
    in_dtypes = {str(a.dtype) for a in ExportedPolicy(out)._fn.in_avals}
    assert in_dtypes == ({"float32", "uint32"} if dtype == "float32" else {"float32", "bfloat16", "uint32"})
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["observations"] == {"obs": {"shape": [20], "dtype": "float32"}}
    assert manifest["n_action_steps"] == 8 and manifest["platforms"] == ["cpu", "cuda"]

    obs = {"obs": np.random.default_rng(1).uniform(0, 512, (3, 2, 20)).astype(np.float32)}
    key_data = np.array([0, 42], np.uint32)
    np.savez(tmp_path / "obs.npz", **obs)
    script = f"""
import sys, numpy as np
from dp_jax.runtime import ExportedPolicy
p = ExportedPolicy({str(out)!r})
obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
np.save({str(tmp_path / "actions.npy")!r}, p(obs, np.array([0, 42], np.uint32)))
assert not any(m.split('.')[0] in ('flax', 'optax', 'orbax') or m in ('dp_jax.policy', 'dp_jax.models')
               for m in sys.modules), 'model code was imported'
"""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-2000:]
    exported_actions = np.load(tmp_path / "actions.npy")

    from dp_jax.evaluate import load_policy

    policy, params, _, _ = load_policy(workdir)
    want = jax.jit(policy.predict_action)(params, obs, jax.random.wrap_key_data(key_data))["action"]
    assert exported_actions.shape == (3, 8, 2)
    np.testing.assert_array_equal(exported_actions, np.asarray(want))


def test_runtime_refuses_bad_observations_and_altered_files(workdir, tmp_path):
    out = export_policy(workdir, tmp_path / "policy", platforms=("cpu",), batch_size=2)
    p = ExportedPolicy(out)
    good = np.zeros((2, 2, 20), np.float32)
    with pytest.raises(ArtifactError, match="dtype float64, expected float32"):
        p({"obs": good.astype(np.float64)}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match=r"shape \(2, 3, 20\), expected \(B, 2, 20\)"):
        p({"obs": np.zeros((2, 3, 20), np.float32)}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match="observation 'obs' missing"):
        p({"image": good}, np.zeros(2, np.uint32))
    with pytest.raises(ArtifactError, match="key_data"):
        p({"obs": good}, np.zeros(2, np.int32))
    with pytest.raises(ArtifactError, match="batch 3: this policy was exported for batch 2 only"):
        p({"obs": np.zeros((3, 2, 20), np.float32)}, np.zeros(2, np.uint32))
    assert p({"obs": good}, np.zeros(2, np.uint32)).shape == (2, 8, 2)

    weights = out / "weights.npz"
    data = bytearray(weights.read_bytes())
    data[-100] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="SHA-256 differs"):
        ExportedPolicy(out)
    with pytest.raises(FileExistsError, match="exists"):
        export_policy(workdir, out, platforms=("cpu",))
