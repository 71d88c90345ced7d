"""Load and run an exported policy (see `dp_jax.export`) with jax and numpy alone: no Flax, no model code.

  policy = ExportedPolicy("policy/")
  actions = policy(obs, key_data)     # obs {name: (B, To, ...)}, key_data (2,) uint32 -> (B, Ta, Da) float32

The artifact directory holds manifest.json (specs, horizons, sampler, hashes), policy.jaxexport (the serialized
StableHLO of the whole inference: normalization, encoders, the sampler loop, unnormalization) and weights.npz.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np

MANIFEST = "manifest.json"


class ArtifactError(ValueError):
    """An exported policy directory that is incomplete, altered or fed the wrong observations."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ExportedPolicy:
    """An exported policy; checks the manifest's hashes on load and every observation's shape and dtype on call."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        manifest_path = self.path / MANIFEST
        if not manifest_path.exists():
            raise ArtifactError(f"{self.path}: no {MANIFEST}; not an exported dp_jax policy")
        self.manifest = json.loads(manifest_path.read_text())
        for name, digest in self.manifest["sha256"].items():
            file = self.path / name
            if not file.exists():
                raise ArtifactError(f"{file}: missing (listed in {MANIFEST})")
            if sha256(file) != digest:
                raise ArtifactError(f"{file}: SHA-256 differs from {MANIFEST}; the artifact was altered")
        self._fn = jax.export.deserialize(bytearray((self.path / self.manifest["function"]).read_bytes()))
        # Compiled once per batch size (Exported.call outside jit re-lowers on every call: ~5 ms of host time).
        self._call = jax.jit(self._fn.call)
        with np.load(self.path / self.manifest["weights"]) as w:  # in the dtypes the function takes (bf16 kernels)
            avals = self._fn.in_avals[: len(w.files)]  # the weights come first
            self._weights = [jax.device_put(w[f"w{i}"].astype(aval.dtype)) for i, aval in enumerate(avals)]
        self.obs_spec = self.manifest["observations"]
        self.n_obs_steps = self.manifest["n_obs_steps"]

    def check(self, obs: dict) -> None:
        """Raises ArtifactError naming the first observation that does not fit the manifest."""
        missing = [k for k in self.obs_spec if k not in obs]
        if missing:
            raise ArtifactError(
                f"observation {missing[0]!r} missing (the policy reads {', '.join(self.obs_spec)})"
            )
        batch = None
        for name, spec in self.obs_spec.items():
            x = obs[name]
            want = (self.n_obs_steps, *spec["shape"])
            if tuple(x.shape[1:]) != want or x.ndim != len(want) + 1:
                raise ArtifactError(
                    f"observation {name!r}: shape {tuple(x.shape)}, expected (B, {', '.join(map(str, want))})"
                )
            if str(x.dtype) != spec["dtype"]:
                raise ArtifactError(f"observation {name!r}: dtype {x.dtype}, expected {spec['dtype']}")
            if batch is not None and x.shape[0] != batch:
                raise ArtifactError(f"observation {name!r}: batch {x.shape[0]} differs from the others ({batch})")
            batch = x.shape[0]
        fixed = self.manifest.get("batch_size", "any")
        if fixed != "any" and batch != fixed:
            raise ArtifactError(f"batch {batch}: this policy was exported for batch {fixed} only")

    def _arguments(self, obs: dict, key_data) -> list:
        """The exported function's arguments (weights, observations in the manifest's order, key data), checked."""
        self.check(obs)
        key_data = np.asarray(key_data)
        if key_data.shape != (2,) or key_data.dtype != np.uint32:
            raise ArtifactError(f"key_data: shape {key_data.shape} dtype {key_data.dtype}, expected (2,) uint32")
        return [self._weights, *(obs[k] for k in self.obs_spec), key_data]

    def __call__(self, obs: dict, key_data) -> np.ndarray:
        """obs {name: (B, To, ...)} in the manifest's dtypes; key_data (2,) uint32 raw PRNG key data.

        Returns the executed action chunk (B, Ta, Da) float32 in the dataset's units.
        """
        return np.asarray(self._call(*self._arguments(obs, key_data)))

    def compiled_text(self, obs: dict, key_data) -> str:
        """Optimized HLO text of the call at obs' batch size, as this process compiles it. For profiling: a device
        trace names XLA's kernels after its instructions (benchmarks/trace_summary.top_kernels)."""
        return self._call.lower(*self._arguments(obs, key_data)).compile().as_text()
