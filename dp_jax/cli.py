"""What every dp_jax command shares: bad input ends with one line on stderr, not a traceback; compiled programs are
kept on disk between runs."""

from __future__ import annotations

import os
import sys

from absl import app, logging


def use_compilation_cache() -> None:
    """Keep compiled programs in JAX's persistent cache, ``$XDG_CACHE_HOME/dp_jax/xla`` (default
    ``~/.cache/dp_jax/xla``), so that a resumed or repeated run loads them instead of compiling again.
    ``$JAX_COMPILATION_CACHE_DIR``, when set, is left to JAX as it is (an empty value turns the cache off)."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    import jax

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    jax.config.update("jax_compilation_cache_dir", os.path.join(base, "dp_jax", "xla"))


def run(main_fn) -> None:
    """Runs an absl main; ValueError / FileNotFoundError (bad input) -> 'error: ...' on stderr and exit code 2.

    Library logging (orbax's per-file notes) is kept to errors; the commands print what a user needs. Compiled
    programs go to the persistent cache (:func:`use_compilation_cache`).
    Set DP_JAX_TRACEBACK=1 to see the traceback instead of the one-line error.
    """

    def quiet_main(argv):
        logging.set_verbosity(logging.ERROR)
        return main_fn(argv)

    use_compilation_cache()
    try:
        app.run(quiet_main)
    except (ValueError, FileNotFoundError) as e:
        if os.environ.get("DP_JAX_TRACEBACK"):
            raise
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
