"""What every dp_jax command shares: bad input ends with one line on stderr, not a traceback."""

from __future__ import annotations

import os
import sys

from absl import app, logging


def run(main_fn) -> None:
    """Runs an absl main; ValueError / FileNotFoundError (bad input) -> 'error: ...' on stderr and exit code 2.

    Library logging (orbax's per-file notes) is kept to errors; the commands print what a user needs.
    Set DP_JAX_TRACEBACK=1 to see the traceback instead of the one-line error.
    """

    def quiet_main(argv):
        logging.set_verbosity(logging.ERROR)
        return main_fn(argv)

    try:
        app.run(quiet_main)
    except (ValueError, FileNotFoundError) as e:
        if os.environ.get("DP_JAX_TRACEBACK"):
            raise
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
