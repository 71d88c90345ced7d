"""dp_jax: Diffusion Policy in JAX/Flax.

The policy library. It imports no simulator, no torch and no tensorflow, so a robot host can install it with
JAX alone.
"""

__version__ = "0.1.0"
