"""What every dp_jax command shares: bad input ends with one line on stderr, not a traceback."""

from __future__ import annotations

import os
import sys

from absl import app


def run(main_fn) -> None:
  """Runs an absl main; ValueError / FileNotFoundError (bad input) -> 'error: ...' on stderr and exit code 2.

  Set DP_JAX_TRACEBACK=1 to see the traceback instead.
  """
  try:
    app.run(main_fn)
  except (ValueError, FileNotFoundError) as e:
    if os.environ.get("DP_JAX_TRACEBACK"):
      raise
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
