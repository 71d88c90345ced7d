"""MuJoCo MJX (and the pipeline stages envs/pusht_mjx patches), imported without the two lines mujoco-mjx prints
to stdout when its optional warp backend is absent. Import mjx from here, before any other mujoco.mjx module."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
    from mujoco.mjx._src import forward as mjx_forward
    from mujoco.mjx._src import solver as mjx_solver

__all__ = ["mjx", "mjx_forward", "mjx_solver"]
