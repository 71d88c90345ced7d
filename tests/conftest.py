"""Test-wide settings that must be in place before JAX starts."""

import dp_jax

dp_jax.set_cpu_xla_flags()  # MJX on the CPU needs it before any test module imports jax
