"""How closely the MJX Push-T physics (envs/pusht_mjx/physics.py) reproduces the pymunk human demonstrations.

Replays the 206 human episodes of pusht_cchi_v7_replay.zarr (data/state, data/action, meta/episode_ends) in the
MJX env, batched with vmap:

(a) one step: every transition t -> t+1 inside an episode starts from the recorded state t (the agent's velocity
    recovered exactly from frames t-1, t and action t-1 by inverting the contact-free PD law, zero at an
    episode's first frame; the block at rest: pymunk is quasi-static and its leftover block velocity is a
    function of that state), applies action t and compares the block pose with the recorded state t+1;
(b) open loop: from each episode's first state, all recorded actions; the final block pose is compared with the
    episode's last recorded state.

Prints a table and writes a JSON (``--out``) and a PNG next to it (histograms of one-step errors, final error per
episode), both atomically.

    python tools/pusht_fidelity.py --max_episodes 20        # quick
    python tools/pusht_fidelity.py --bench                  # all episodes + throughput at batch 1 and 256
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax
import jax.numpy as jnp
from tqdm.auto import tqdm

import dp_jax
from envs.pusht_mjx import physics as P

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "pusht_fidelity.json"


# ----------------------------------------------------------------------------------------------------------------
def load_episodes(path, max_episodes: int | None = None):
    """-> state (T, 5) float64, action (T, 2) float64, episode_ends (E,) of the first max_episodes episodes."""
    import zarr

    g = zarr.open(str(path), mode="r")
    ends = np.asarray(g["meta/episode_ends"]).astype(np.int64)
    if max_episodes is not None:
        ends = ends[: int(max_episodes)]
    n = int(ends[-1])
    state = np.asarray(g["data/state"][:n]).astype(np.float64)
    action = np.asarray(g["data/action"][:n]).astype(np.float64)
    return state, action, ends


def agent_velocities(state, action, ends):
    """(T, 2) agent velocity at each frame, PD-consistent (see P.agent_velocity_from_frames); 0 at episode starts."""
    v = np.zeros((len(state), 2))
    v[1:] = P.agent_velocity_from_frames(state[:-1, :2], state[1:, :2], action[:-1])
    v[np.concatenate([[0], ends[:-1]])] = 0.0
    return v


def angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def one_step_predictions(phys, s0, v0, act, batch: int = 2048, progress: bool = True):
    """Block-and-agent state5 after one action from each (s0, v0), batched; float64 (N, 5)."""

    def one(s5, v, a):
        return P.get_state5(phys.step(phys.reset(s5, v), a))

    f = dp_jax.sim_jit(jax.vmap(one))
    n = len(s0)
    out = []
    for i in tqdm(range(0, n, batch), desc="one-step", disable=not progress, leave=False):
        j = np.arange(i, min(i + batch, n))
        pad = batch - len(j) if n > batch else 0
        j = np.concatenate([j, np.full(pad, j[-1])])
        out.append(np.asarray(f(s0[j].astype(np.float32), v0[j].astype(np.float32), act[j].astype(np.float32))))
    return np.concatenate(out)[:n].astype(np.float64)


def open_loop(phys, state, action, ends, chunk: int = 16, progress: bool = True):
    """Per episode, the state5 trajectory from its first recorded state under all its recorded actions.
    Returns a list of (L_e, 5) arrays aligned with the recorded states (row 0 = the first state)."""
    starts = np.concatenate([[0], ends[:-1]])
    lens = ends - starts
    n_ep, t_max = len(ends), int(lens.max())
    acts = np.zeros((n_ep, t_max, 2), np.float32)
    for e, (a0, a1) in enumerate(zip(starts, ends)):
        acts[e, : a1 - a0] = action[a0:a1]
        acts[e, a1 - a0 :] = action[a1 - 1]
    st = dp_jax.sim_jit(jax.vmap(phys.reset))(jnp.asarray(state[starts], jnp.float32))

    def run(st, acts_chunk):  # acts_chunk (N, chunk, 2)
        def body(st, a):
            st = jax.vmap(phys.step)(st, a)
            return st, P.get_state5(st)

        return jax.lax.scan(body, st, jnp.swapaxes(acts_chunk, 0, 1))

    run = dp_jax.sim_jit(run)
    traj = [np.asarray(state[starts], np.float64)[:, None]]
    n_chunks = -(-(t_max - 1) // chunk)
    pad = n_chunks * chunk - (t_max - 1)
    acts_p = np.concatenate([acts[:, : t_max - 1], np.repeat(acts[:, -1:], pad, 1)], 1) if pad else acts[:, :-1]
    for c in tqdm(range(n_chunks), desc="open-loop", disable=not progress, leave=False):
        st, s5 = run(st, jnp.asarray(acts_p[:, c * chunk : (c + 1) * chunk]))
        traj.append(np.swapaxes(np.asarray(s5, np.float64), 0, 1))
    traj = np.concatenate(traj, 1)
    return [traj[e, : lens[e]] for e in range(n_ep)]


def throughput(phys, batch_sizes=(1, 256), n_steps: int = 50, seed: int = 0):
    """env steps/s (one step = 10 physics steps) of jitted step at batch 1 and of vmapped step at larger batches."""
    rng = np.random.default_rng(seed)
    res = {}
    for b in batch_sizes:
        s5 = np.concatenate(
            [rng.uniform(50, 450, (b, 2)), rng.uniform(100, 400, (b, 2)), rng.uniform(-np.pi, np.pi, (b, 1))], 1
        )
        acts = jnp.asarray(rng.uniform(50, 450, (n_steps, b, 2)), jnp.float32)
        if b == 1:
            st = dp_jax.sim_jit(phys.reset)(jnp.asarray(s5[0], jnp.float32))
            f = dp_jax.sim_jit(phys.step)
            acts = acts[:, 0]
        else:
            st = dp_jax.sim_jit(jax.vmap(phys.reset))(jnp.asarray(s5, jnp.float32))
            f = dp_jax.sim_jit(jax.vmap(phys.step))
        st = jax.block_until_ready(f(st, acts[0]))
        t0 = time.perf_counter()
        for t in range(n_steps):
            st = f(st, acts[t])
        jax.block_until_ready(st)
        res[str(b)] = b * n_steps / (time.perf_counter() - t0)
    return res


# ----------------------------------------------------------------------------------------------------------------
def _stats(x):
    x = np.asarray(x)
    return {
        "median": float(np.median(x)),
        "mean": float(np.mean(x)),
        "p90": float(np.percentile(x, 90)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def _atomic_write_bytes(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _plot_png(path: Path, pos_err, ang_err, final_pos, final_ang):
    """Three panels drawn with PIL (matplotlib is not a dependency): log10 histograms of the one-step position
    and angle errors, and the open-loop final position error per episode."""
    import io

    from PIL import Image, ImageDraw

    W, H, pad = 1500, 460, 50
    img = Image.new("RGB", (W, H), "white")
    dr = ImageDraw.Draw(img)
    panels = [
        ("one-step block position error, log10 px", np.log10(np.maximum(pos_err, 1e-6)), (-6, 2)),
        ("one-step block angle error, log10 rad", np.log10(np.maximum(ang_err, 1e-7)), (-7, 0)),
    ]
    pw = (W - 4 * pad) // 3
    for k, (title, x, (lo, hi)) in enumerate(panels):
        x0 = pad + k * (pw + pad)
        counts, _ = np.histogram(x, bins=40, range=(lo, hi))
        cmax = max(1, counts.max())
        dr.text((x0, 10), f"{title} (n={len(x)})", fill="black")
        dr.rectangle([x0, pad, x0 + pw, H - pad], outline="black")
        bw = pw / len(counts)
        for i, c in enumerate(counts):
            h = (H - 2 * pad) * c / cmax
            dr.rectangle([x0 + i * bw, H - pad - h, x0 + (i + 1) * bw - 1, H - pad], fill=(70, 110, 200))
        for t in range(lo, hi + 1):
            xt = x0 + pw * (t - lo) / (hi - lo)
            dr.line([xt, H - pad, xt, H - pad + 5], fill="black")
            dr.text((xt - 6, H - pad + 8), str(t), fill="black")
        med = np.median(x)
        xm = x0 + pw * (med - lo) / (hi - lo)
        dr.line([xm, pad, xm, H - pad], fill="red")
        dr.text((x0 + 5, pad + 5), f"median 10^{med:.2f}; max count {cmax}", fill="red")
    x0 = pad + 2 * (pw + pad)
    n = len(final_pos)
    vmax = max(1e-3, float(np.max(final_pos)))
    dr.text((x0, 10), f"open-loop final block position error per episode, px (max {vmax:.2f})", fill="black")
    dr.rectangle([x0, pad, x0 + pw, H - pad], outline="black")
    bw = pw / n
    for i, e in enumerate(final_pos):
        h = (H - 2 * pad) * e / vmax
        dr.rectangle([x0 + i * bw, H - pad - h, x0 + (i + 1) * bw, H - pad], fill=(200, 90, 60))
    dr.text(
        (x0 + 5, pad + 5), f"median {np.median(final_pos):.3f} px, {np.median(final_ang):.4f} rad", fill="black"
    )
    dr.text((x0, H - pad + 8), "episode index ->", fill="black")
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    _atomic_write_bytes(path, buf.getvalue())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="pusht_cchi_v7_replay.zarr")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="JSON output (the PNG goes next to it)")
    ap.add_argument("--max_episodes", type=int, default=None, help="only the first N episodes (quick runs)")
    ap.add_argument("--batch", type=int, default=2048, help="transitions per vmapped one-step batch")
    ap.add_argument("--no_open_loop", action="store_true", help="skip the open-loop replay")
    ap.add_argument("--bench", action="store_true", help="also time env steps/s at batch 1 and 256")
    ap.add_argument("--no_plot", action="store_true")
    args = ap.parse_args(argv)

    t_start = time.time()
    state, action, ends = load_episodes(args.data, args.max_episodes)
    phys = P.PushTPhysics()
    vel = agent_velocities(state, action, ends)
    last = np.zeros(len(state), bool)
    last[ends - 1] = True
    idx = np.flatnonzero(~last)

    t0 = time.time()
    pred = one_step_predictions(phys, state[idx], vel[idx], action[idx], batch=args.batch)
    t_one = time.time() - t0
    nxt = state[idx + 1]
    pos_err = np.linalg.norm(pred[:, 2:4] - nxt[:, 2:4], axis=1)
    ang_err = angle_diff(pred[:, 4], nxt[:, 4])
    agent_err = np.linalg.norm(pred[:, :2] - nxt[:, :2], axis=1)
    moving = np.linalg.norm(nxt[:, 2:4] - state[idx, 2:4], axis=1) > 1e-3

    res = {
        "median_one_step_pos_err_px": float(np.median(pos_err)),
        "median_one_step_angle_err_rad": float(np.median(ang_err)),
        "one_step_pos_err_px": _stats(pos_err),
        "one_step_angle_err_rad": _stats(ang_err),
        "one_step_moving_pos_err_px": _stats(pos_err[moving]),
        "one_step_moving_angle_err_rad": _stats(ang_err[moving]),
        "one_step_agent_err_px_max": float(agent_err.max()),
        "n_transitions": len(idx),
        "n_moving_transitions": int(moving.sum()),
        "n_episodes": len(ends),
        "one_step_wall_s": t_one,
    }
    final_pos = final_ang = None
    if not args.no_open_loop:
        t0 = time.time()
        trajs = open_loop(phys, state, action, ends)
        res["open_loop_wall_s"] = time.time() - t0
        starts = np.concatenate([[0], ends[:-1]])
        final_pos = np.array([np.linalg.norm(tr[-1, 2:4] - state[e - 1, 2:4]) for tr, e in zip(trajs, ends)])
        final_ang = np.array([angle_diff(tr[-1, 4], state[e - 1, 4]) for tr, e in zip(trajs, ends)])
        mean_pos = np.array(
            [np.linalg.norm(tr[:, 2:4] - state[a:e, 2:4], axis=1).mean() for tr, a, e in zip(trajs, starts, ends)]
        )
        res.update(
            {
                "median_final_pos_err_px": float(np.median(final_pos)),
                "median_final_angle_err_rad": float(np.median(final_ang)),
                "final_pos_err_px": _stats(final_pos),
                "final_angle_err_rad": _stats(final_ang),
                "open_loop_mean_pos_err_px": _stats(mean_pos),
                "final_pos_err_px_per_episode": [float(x) for x in final_pos],
                "frac_episodes_final_pos_err_below_1px": float(np.mean(final_pos < 1.0)),
            }
        )
    if args.bench:
        res["env_steps_per_s"] = throughput(phys)
    res.update(
        {
            "model": {
                "timestep": phys.dt,
                "n_substeps": phys.n_substeps,
                "solver": "Newton",
                "iterations": int(phys.mj_model.opt.iterations),
                "contact_law": "chipmunk split impulse" if phys.split_bias else "mujoco solref",
                "walls": phys.walls,
            },
            "device": str(jax.devices()[0].device_kind) + f" ({jax.default_backend()})",
            "jax_version": jax.__version__,
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "total_wall_s": time.time() - t_start,
        }
    )

    # table
    rows = [
        ("one-step pos err px (all)", res["one_step_pos_err_px"]),
        ("one-step angle err rad (all)", res["one_step_angle_err_rad"]),
        ("one-step pos err px (moving)", res["one_step_moving_pos_err_px"]),
        ("one-step angle err rad (moving)", res["one_step_moving_angle_err_rad"]),
    ]
    if final_pos is not None:
        rows += [
            ("open-loop final pos err px", res["final_pos_err_px"]),
            ("open-loop final angle err rad", res["final_angle_err_rad"]),
            ("open-loop mean pos err px", res["open_loop_mean_pos_err_px"]),
        ]
    print(f"{len(ends)} episodes, {len(idx)} transitions ({moving.sum()} with the block moving)")
    print(f"{'metric':34s} {'median':>10s} {'mean':>10s} {'p90':>10s} {'p99':>10s} {'max':>10s}")
    for name, st in rows:
        print(f"{name:34s} " + " ".join(f"{st[k]:10.4g}" for k in ("median", "mean", "p90", "p99", "max")))
    if args.bench:
        print("env steps/s:", {k: round(v) for k, v in res["env_steps_per_s"].items()})

    out = Path(args.out)
    _atomic_write_bytes(out, (json.dumps(res, indent=2) + "\n").encode())
    if not args.no_plot:
        _plot_png(
            out.with_suffix(".png"),
            pos_err,
            ang_err,
            final_pos if final_pos is not None else np.zeros(1),
            final_ang if final_ang is not None else np.zeros(1),
        )
    print(f"wrote {out}" + ("" if args.no_plot else f" and {out.with_suffix('.png')}"))
    return res


if __name__ == "__main__":
    main()
