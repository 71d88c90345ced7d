"""PyTorch baseline of dp_jax's Diffusion Policy networks and training step (benchmarks only; not a dp_jax dependency)."""
