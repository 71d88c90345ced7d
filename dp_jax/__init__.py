"""dp_jax: Diffusion Policy in JAX/Flax.

The policy library. It imports no simulator, no torch and no tensorflow, so a robot host can install it with
JAX alone.
"""

import functools

__version__ = "0.1.0"


@functools.cache
def sim_compiler_options() -> dict | None:
    """XLA compile options for jitted simulator code (MJX physics, the JAX renderers); None where none are needed.

    On the CPU with jaxlib < 0.11, XLA's fusion emitters make MJX forward kinematics slow down exponentially
    with kinematic-chain depth (three batched MJX Lift steps: 21 s with them, 0.09 s without) and the Push-T
    renderer ~2x slower. Turned off for the whole process (XLA_FLAGS) they also slowed other compilations (the
    smoke Push-T train state's init: 14.1 s instead of 8.8 s), so only simulator computations get the option.
    Only the CPU backend reads it, and jaxlib 0.11 no longer knows it, so there it is not set.
    """
    from importlib import metadata

    try:
        major, minor = (int(x) for x in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return None
    return {"xla_cpu_use_fusion_emitters": False} if (major, minor) < (0, 11) else None


def sim_jit(fun=None, **jit_kwargs):
    """``jax.jit`` with :func:`sim_compiler_options`, for computations that step or render a simulator.

    Use it as ``sim_jit(f)``, ``@sim_jit`` or ``@sim_jit(static_argnames=...)``; keyword arguments go to jax.jit.
    """
    import jax

    if fun is None:
        return functools.partial(sim_jit, **jit_kwargs)
    return jax.jit(fun, compiler_options=sim_compiler_options(), **jit_kwargs)
