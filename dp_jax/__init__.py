"""dp_jax: Diffusion Policy in JAX/Flax.

The policy library. It imports no simulator, no torch and no tensorflow, so a robot host can install it with
JAX alone.
"""

__version__ = "0.1.0"


def set_cpu_xla_flags() -> None:
    """Turns off XLA's CPU fusion emitters (adds to XLA_FLAGS); must run before jax is imported.

    MJX forward kinematics slows down exponentially with kinematic-chain depth on the CPU with them on, and the
    JAX Push-T renderer runs ~2x faster without them. Only the CPU backend reads the flag, and jaxlib 0.11 no longer
    knows it (XLA then refuses to start), so it is set for older jaxlib only.
    """
    import os
    from importlib import metadata

    try:
        major, minor = (int(x) for x in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return
    if (major, minor) >= (0, 11):
        return
    flag = "--xla_cpu_use_fusion_emitters=false"
    if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
