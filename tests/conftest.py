"""Test-wide settings that must be in place before JAX starts."""

import os

# MJX forward kinematics slows down exponentially with chain depth on the CPU unless XLA's fusion emitters are off
# (see the project's simulation notes); set before any test module imports jax.
if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
