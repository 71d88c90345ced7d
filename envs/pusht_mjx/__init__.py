"""Push-T in JAX/MJX: physics, exact coverage and a pure-JAX renderer of gym-pusht's observation."""
