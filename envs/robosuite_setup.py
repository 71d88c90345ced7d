r"""Make the interpreter that runs robosuite: a virtual environment with the ``robomimic`` extra's packages.

  python -m envs.robosuite_setup [--dir=.robosuite]

robosuite 1.5 needs MuJoCo 3.3, which cannot share an environment with the ``sim`` extra's MuJoCo 4 (used by MJX),
so robosuite runs in worker processes of its own interpreter (``envs/robosuite_eval.py``). This creates it
(``python -m venv`` plus ``pip install`` of the packages the ``robomimic`` extra of pyproject.toml lists) unless it
already imports robosuite, and prints its path. :func:`robosuite_python` finds it afterwards:
``$DP_JAX_ROBOSUITE_PYTHON`` if set, else ``<checkout>/.robosuite/bin/python`` if it exists, else this interpreter.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIR = REPO_ROOT / ".robosuite"


def robosuite_python() -> str:
    """The interpreter robosuite workers run in (see the module docstring)."""
    if os.environ.get("DP_JAX_ROBOSUITE_PYTHON"):
        return os.environ["DP_JAX_ROBOSUITE_PYTHON"]
    venv_python = DEFAULT_DIR / "bin" / "python"
    return str(venv_python) if venv_python.exists() else sys.executable


def worker_env() -> dict[str, str]:
    """The environment of a robosuite process started from this one: the repository importable, MuJoCo on EGL
    unless MUJOCO_GL says otherwise, and one BLAS thread unless set (many workers, each running a BLAS pool per
    core for the controller's linear algebra, oversubscribe the CPU)."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def robomimic_requirements() -> list[str]:
    """The ``robomimic`` extra of pyproject.toml (robosuite, MuJoCo 3.3, numpy < 2, h5py, tqdm)."""
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    return list(project["optional-dependencies"]["robomimic"])


def has_robosuite(python: str) -> bool:
    """True if `python` imports robosuite."""
    return subprocess.run([python, "-c", "import robosuite"], check=False, capture_output=True).returncode == 0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--dir", type=Path, default=DEFAULT_DIR, help="virtual environment to create (default: %(default)s)"
    )
    args = p.parse_args(argv)
    python = args.dir / "bin" / "python"
    if python.exists() and has_robosuite(str(python)):
        print(f"robosuite interpreter: {python} (already set up)")
        return
    print(f"creating {args.dir} with {', '.join(robomimic_requirements())}", flush=True)
    steps = (
        [sys.executable, "-m", "venv", str(args.dir)],
        [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *robomimic_requirements()],
    )
    for cmd in steps:
        if subprocess.run(cmd, check=False).returncode != 0:
            shutil.rmtree(args.dir, ignore_errors=True)  # no half-made interpreter left for robosuite_python()
            sys.exit(f"envs.robosuite_setup: `{' '.join(cmd[:4])} ...` failed; {args.dir} removed")
    if not has_robosuite(str(python)):
        shutil.rmtree(args.dir, ignore_errors=True)
        sys.exit(f"envs.robosuite_setup: the new {python} cannot import robosuite; {args.dir} removed")
    print(f"robosuite interpreter: {python}")


if __name__ == "__main__":
    main()
