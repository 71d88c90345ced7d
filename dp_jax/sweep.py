r"""Sweep evaluation settings of a trained policy in MJX Push-T: checkpoints x rollout seeds x Ta x latency x sampler.

  python -m dp_jax.sweep --workdir=DIR [--checkpoints=all|latest|10000,20000] [--seeds=0,1,2]
      [--action_steps=1,2,4,8] [--latency_steps=0,1,2,4] [--sampler=ddim] [--sampler_steps=10,16,100]
      [--num_episodes=1024] [--max_steps=300] [--video_episodes=4] [--out=DIR/sweep]

Every grid cell is one `dp_jax.rollout` of all episodes as one compiled program. Programs are compiled once per
distinct shape (Ta, latency, sampler, denoising steps) and reused where only data changes (checkpoint weights and
the rollout seed). Every cell starts from the same initial states (the paper's test seeds config.eval.first_seed..,
as `dp_jax.evaluate` uses), so settings are compared on the same episodes; the rollout seed is the PRNG seed of
the policy's sampling noise (seed s here is `dp_jax.evaluate.evaluate_policy(..., env="pusht_mjx", seed=s)`).

Writes to --out (default DIR/sweep), each file through a temporary file renamed when complete:
  sweep.json              one row per cell (grid values, mean_score, success_rate, n_episodes, wall_s, ...), plus
                          device, jax_version and date; rewritten after every cell while the sweep runs
  sweep.md                the settings table (mean and min-max over seeds) and every row
  score_vs_<axis>.png     mean score against each grid axis with more than one value (training step, Ta,
                          latency steps, sampler steps): one line per combination of the other settings, the mean
                          over seeds with min-max bars
  grid.mp4                the first --video_episodes episodes of the best and the worst setting, tiled
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from dp_jax import rollout as rollout_lib
from dp_jax.policy import DiffusionPolicy

# The grid's axes in row order; SETTING_KEYS are all but the rollout seed (a setting is scored over its seeds).
GRID_KEYS = ("step", "seed", "action_steps", "latency_steps", "sampler", "sampler_steps")
SETTING_KEYS = ("step", "action_steps", "latency_steps", "sampler", "sampler_steps")
SAMPLERS = ("ddpm", "ddim")
SHORT = {"step": "step", "action_steps": "Ta", "latency_steps": "L", "sampler": "sampler", "sampler_steps": "K"}


# Grid ---------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Grid:
    """The values of each axis, validated, duplicates removed, in the order given."""

    steps: tuple[int, ...]
    seeds: tuple[int, ...]
    action_steps: tuple[int, ...]
    latency_steps: tuple[int, ...]
    samplers: tuple[str, ...]
    sampler_steps: tuple[int, ...]

    @property
    def size(self) -> int:
        return math.prod(
            len(v)
            for v in (
                self.steps,
                self.seeds,
                self.action_steps,
                self.latency_steps,
                self.samplers,
                self.sampler_steps,
            )
        )

    def as_dict(self) -> dict:
        return {
            "step": list(self.steps),
            "seed": list(self.seeds),
            "action_steps": list(self.action_steps),
            "latency_steps": list(self.latency_steps),
            "sampler": list(self.samplers),
            "sampler_steps": list(self.sampler_steps),
        }


def _unique(values) -> tuple:
    return tuple(dict.fromkeys(values))


def _ints(
    flag: str, values, lo: int, hi: int | None = None, name: str = "values", why: str = ""
) -> tuple[int, ...]:
    values = tuple(values)
    if not values:
        raise ValueError(f"--{flag}: give at least one value")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"--{flag}={v!r}: expected integers")  # noqa: TRY004 (bad input: one-line error)
        if v < lo or (hi is not None and v > hi):
            bounds = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise ValueError(f"--{flag}={v}: {name} must be {bounds}{why}")
    return _unique(int(v) for v in values)


def validate_grid(
    policy: DiffusionPolicy,
    steps: Sequence[int],
    seeds: Sequence[int] = (0,),
    action_steps: Sequence[int] | None = None,
    latency_steps: Sequence[int] = (0,),
    samplers: Sequence[str] | None = None,
    sampler_steps: Sequence[int] | None = None,
) -> Grid:
    """Checks every axis value against the policy; raises ValueError naming the flag and its limit.

    None takes the policy's own value (its Ta, sampler and denoising steps).
    """
    to, tp = policy.n_obs_steps, policy.horizon
    ta = _ints(
        "action_steps",
        (policy.n_action_steps,) if action_steps is None else action_steps,
        1,
        tp - to + 1,
        "Ta",
        f" (horizon {tp} - n_obs_steps {to} + 1)",
    )
    samplers = _unique((policy.sampler,) if samplers is None else samplers)
    if not samplers:
        raise ValueError("--sampler: give at least one value")
    for s in samplers:
        if s not in SAMPLERS:
            raise ValueError(f"--sampler={s}: unknown sampler (use {' or '.join(SAMPLERS)})")
    k = policy.schedule.num_train_steps
    return Grid(
        steps=_ints("checkpoints", steps, 0, None, "training steps"),
        seeds=_ints("seeds", seeds, 0, 2**32 - 1, "rollout seeds"),
        action_steps=ta,
        latency_steps=_ints("latency_steps", latency_steps, 0, None, "latency steps"),
        samplers=samplers,
        sampler_steps=_ints(
            "sampler_steps",
            (policy.num_inference_steps,) if sampler_steps is None else sampler_steps,
            1,
            k,
            "denoising steps",
            f" (the policy was trained with {k} diffusion steps)",
        ),
    )


# Compiled rollouts --------------------------------------------------------------------------------------------------


def _shape_key(tree) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return (
        treedef,
        tuple((np.shape(x), str(x.dtype) if hasattr(x, "dtype") else type(x).__name__) for x in leaves),
    )


class RolloutCache:
    """Compiled rollouts of one policy architecture in one env, one per program shape.

    The program depends on Ta, latency, sampler, denoising steps, episode length, video episodes and the shapes
    of params and initial states; checkpoint weights, initial states and the PRNG key are its inputs, so cells
    that differ only in those reuse it. `compiles` counts the programs built.
    """

    def __init__(self, policy: DiffusionPolicy, env: rollout_lib.BatchedEnv, num_steps: int):
        self.policy, self.env, self.num_steps = policy, env, num_steps
        self._compiled: dict[tuple, Any] = {}
        self.compiles = 0

    def get(self, params, init_states, rng, ta, latency, sampler, sampler_steps, video_episodes=0):
        """-> (compiled fn(params, init_states, rng) -> rollout result, seconds spent compiling now)."""
        key = (ta, latency, sampler, sampler_steps, video_episodes, _shape_key(params), _shape_key(init_states))
        if key in self._compiled:
            return self._compiled[key], 0.0
        if video_episodes and self.env.render is None:
            raise ValueError("--video_episodes: this env has no render function (use --video_episodes=0)")
        policy = dataclasses.replace(self.policy, n_action_steps=ta)

        run = rollout_lib.make_rollout(
            policy,
            self.env,
            self.num_steps,
            latency_steps=latency,
            video_episodes=video_episodes,
            sampler=sampler,
            num_inference_steps=sampler_steps,
        )

        t0 = time.perf_counter()
        compiled = run.lower(params, init_states, rng).compile()
        self.compiles += 1
        self._compiled[key] = compiled
        return compiled, time.perf_counter() - t0


# Evaluation ---------------------------------------------------------------------------------------------------------


def evaluate_grid(
    policy: DiffusionPolicy,
    params_by_step: Mapping[int, Any],
    env: rollout_lib.BatchedEnv,
    init_states,
    num_steps: int,
    seeds: Sequence[int] = (0,),
    action_steps: Sequence[int] | None = None,
    latency_steps: Sequence[int] = (0,),
    samplers: Sequence[str] | None = None,
    sampler_steps: Sequence[int] | None = None,
    progress: bool = False,
    on_row: Callable[[dict], None] | None = None,
    cache: RolloutCache | None = None,
) -> list[dict]:
    """Rolls the policy out for every grid cell: checkpoints x seeds x Ta x latency x sampler x denoising steps.

    params_by_step: {training step: params, or a zero-argument function loading them (called once, when the
    step's cells run)}. init_states: a batched env state (leading axis: episodes), the same for every cell.
    None for action_steps / samplers / sampler_steps takes the policy's own value.

    Returns one row per cell, in grid order (checkpoint outermost, seed innermost): the grid values, mean_score,
    success_rate, score_sem (standard error over episodes), n_episodes, num_steps, policy_calls (policy
    evaluations per episode, ceil(num_steps / Ta)), wall_s (the rollout alone) and compile_s (0 when the
    compiled program was reused). on_row(row) is called as each row completes.
    """
    grid = validate_grid(policy, list(params_by_step), seeds, action_steps, latency_steps, samplers, sampler_steps)
    cache = cache or RolloutCache(policy, env, num_steps)
    if cache.policy is not policy or cache.env is not env or cache.num_steps != num_steps:
        raise ValueError("evaluate_grid: the rollout cache was built for another policy, env or episode length")
    from tqdm import tqdm

    rows = []
    inner = list(
        itertools.product(grid.action_steps, grid.latency_steps, grid.samplers, grid.sampler_steps, grid.seeds)
    )
    with tqdm(total=grid.size, desc="sweep", unit="cell", disable=not progress, dynamic_ncols=True) as bar:
        for step in grid.steps:
            params = params_by_step[step]
            params = params() if callable(params) else params
            for ta, latency, sampler, n, seed in inner:
                rng = jax.random.PRNGKey(seed)
                fn, compile_s = cache.get(params, init_states, rng, ta, latency, sampler, n)
                t0 = time.perf_counter()
                out = jax.block_until_ready(fn(params, init_states, rng))
                wall_s = time.perf_counter() - t0
                s = rollout_lib.summarize(out)
                max_reward = np.asarray(s["episode_max_reward"])
                row = {
                    "step": step,
                    "seed": seed,
                    "action_steps": ta,
                    "latency_steps": latency,
                    "sampler": sampler,
                    "sampler_steps": n,
                    "mean_score": s["mean_score"],
                    "success_rate": s["success_rate"],
                    "score_sem": float(max_reward.std(ddof=1) / math.sqrt(len(max_reward)))
                    if len(max_reward) > 1
                    else 0.0,
                    "n_episodes": s["n_episodes"],
                    "num_steps": num_steps,
                    "policy_calls": math.ceil(num_steps / ta),
                    "wall_s": wall_s,
                    "compile_s": compile_s,
                }
                rows.append(row)
                if on_row is not None:
                    on_row(row)
                bar.set_postfix_str(f"{setting_label(row)} seed={seed}: {row['mean_score']:.3f}", refresh=False)
                bar.update()
            del params
    return rows


def aggregate(rows: Sequence[dict]) -> list[dict]:
    """One entry per setting (the grid values but the seed), over its seeds: mean/min/max/std of mean_score."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in SETTING_KEYS), []).append(r)
    out = []
    for key, rs in groups.items():
        scores = np.array([r["mean_score"] for r in rs])
        out.append(
            {
                **dict(zip(SETTING_KEYS, key)),
                "seeds": [r["seed"] for r in rs],
                "mean_score": float(scores.mean()),
                "min_score": float(scores.min()),
                "max_score": float(scores.max()),
                "std_score": float(scores.std(ddof=1)) if len(scores) > 1 else 0.0,
                "success_rate": float(np.mean([r["success_rate"] for r in rs])),
            }
        )
    return out


def best_and_worst(rows: Sequence[dict]) -> tuple[dict, dict]:
    """The settings with the highest and lowest mean score over seeds (the first one on ties)."""
    agg = aggregate(rows)
    best = max(agg, key=lambda a: a["mean_score"])
    worst = min(agg, key=lambda a: a["mean_score"])
    return best, worst


def setting_label(s: Mapping, keys: Sequence[str] = SETTING_KEYS) -> str:
    """'step=40 Ta=8 L=0 ddim/16' for the keys given (sampler and sampler_steps together as sampler/K)."""
    parts = []
    for k in keys:
        if k == "sampler":
            parts.append(f"{s['sampler']}/{s['sampler_steps']}" if "sampler_steps" in keys else s["sampler"])
        elif k == "sampler_steps":
            if "sampler" not in keys:
                parts.append(f"K={s['sampler_steps']}")
        else:
            parts.append(f"{SHORT[k]}={s[k]}")
    return " ".join(parts)


# Files --------------------------------------------------------------------------------------------------------------


def _atomic(path: Path, write: Callable[[str], None]) -> None:
    """write(tmp_path) then rename onto path, so a reader never sees a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_text(path: Path, text: str) -> None:
    _atomic(path, lambda tmp: Path(tmp).write_text(text))


def _fmt(x: float) -> str:
    return f"{x:.3f}"


def markdown_report(doc: dict) -> str:
    """sweep.json's document as a Markdown page: setup, best/worst, settings over seeds, every row."""
    rows, grid = doc["rows"], doc["grid"]
    lines = [
        f"# Sweep of {doc['workdir']}",
        "",
        f"- date: {doc['date']}; device: {doc['device']}; jax {doc['jax_version']}",
        (
            f"- env: {doc['env']}, {doc['n_episodes']} episodes of {doc['num_steps']} steps from initial-state "
            f"seeds {doc['first_init_seed']}..{doc['first_init_seed'] + doc['n_episodes'] - 1}; "
            f"policy: To={doc['n_obs_steps']}, horizon {doc['horizon']}"
        ),
        "- grid: " + "; ".join(f"{k} = {', '.join(map(str, v))}" for k, v in grid.items()),
        (
            f"- {len(rows)} cells, {doc['compiles']} compiled programs, {doc['total_wall_s']:.1f} s in all"
            + ("" if doc["complete"] else " (**incomplete**)")
        ),
        "",
        "Score: mean over episodes of the per-episode max coverage reward; success: coverage > 0.95 at some step.",
        "Ta: executed actions per policy call; L: observation latency (control steps); K: denoising steps.",
        "",
    ]
    if rows:
        best, worst = best_and_worst(rows)
        lines += [
            f"**best:** {setting_label(best)}: score {_fmt(best['mean_score'])}  ",
            f"**worst:** {setting_label(worst)}: score {_fmt(worst['mean_score'])}",
            "",
            "## Settings (over rollout seeds)",
            "",
            "| step | Ta | L | sampler | K | mean score | min | max | success | seeds |",
            "|---:|---:|---:|:--|---:|---:|---:|---:|---:|---:|",
        ]
        for a in sorted(aggregate(rows), key=lambda a: -a["mean_score"]):
            lines.append(
                f"| {a['step']} | {a['action_steps']} | {a['latency_steps']} | {a['sampler']} | "
                f"{a['sampler_steps']} | {_fmt(a['mean_score'])} | {_fmt(a['min_score'])} | "
                f"{_fmt(a['max_score'])} | {_fmt(a['success_rate'])} | {len(a['seeds'])} |"
            )
        lines += [
            "",
            "## All cells",
            "",
            "| step | seed | Ta | L | sampler | K | mean score | ± s.e. | success | rollout s | compile s |",
            "|---:|---:|---:|---:|:--|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            lines.append(
                f"| {r['step']} | {r['seed']} | {r['action_steps']} | {r['latency_steps']} | {r['sampler']} | "
                f"{r['sampler_steps']} | {_fmt(r['mean_score'])} | {_fmt(r['score_sem'])} | "
                f"{_fmt(r['success_rate'])} | {r['wall_s']:.2f} | {r['compile_s']:.1f} |"
            )
    return "\n".join(lines) + "\n"


# Plots (PIL) ---------------------------------------------------------------------------------------------------------

PLOT_AXES = {
    "step": ("training step", True),  # (axis label, numeric spacing: False puts the values at equal spacing)
    "action_steps": ("executed actions per policy call (Ta)", False),
    "latency_steps": ("observation latency (control steps)", False),
    "sampler_steps": ("denoising steps", False),
}
PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
]  # fmt: skip
MAX_SERIES = len(PALETTE)
AXIS_TITLES = {
    "step": "training step",
    "action_steps": "Ta",
    "latency_steps": "latency",
    "sampler_steps": "denoising steps",
}
BANNER_H = 40  # video caption height (even: H.264 wants even frame sizes)


def _font(size: int):
    from PIL import ImageFont

    for name in ("DejaVuSans.ttf", "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "Arial.ttf"):
        try:
            return ImageFont.truetype(name, size)
        except OSError:
            pass
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        return ImageFont.load_default()


def _y_range(values: Sequence[float]) -> tuple[float, float, float]:
    """(low, high, tick step) of a score axis inside [0, 1] that holds the values with 4-10 ticks."""
    lo, hi = min(values), max(values)
    span = max(hi - lo, 0.02)
    for tick in (0.005, 0.01, 0.02, 0.05, 0.1, 0.2):
        if span / tick <= 8:
            break
    low = max(0.0, math.floor((lo - 0.15 * span) / tick) * tick)
    high = min(1.0, math.ceil((hi + 0.15 * span) / tick) * tick)
    if high - low < 4 * tick:  # room around flat lines
        low, high = max(0.0, low - 2 * tick), min(1.0, high + 2 * tick)
    return low, high, tick


def plot_series(
    series: Sequence[dict], title: str, xlabel: str, ylabel: str, numeric_x: bool, size=(960, 560), scale: int = 3
):
    """A line plot as a PIL image. series: [{"label", "x": [...], "y": [...], "lo": [...], "hi": [...]}].

    lo/hi (min/max over seeds) are drawn as vertical bars; the y axis spans the data inside [0, 1]. numeric_x
    spaces x by value, otherwise the distinct x values are equally spaced. Drawn at `scale` times the size and
    downsampled, for smooth lines.
    """
    from PIL import Image, ImageDraw

    S = scale
    w, h = size[0] * S, size[1] * S
    font, small = _font(15 * S), _font(13 * S)
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    left, right, top, bottom = 78 * S, w - 260 * S, 48 * S, h - 62 * S
    xs = sorted({x for s in series for x in s["x"]})
    if numeric_x and len(xs) > 1:
        lo_x, hi_x = xs[0], xs[-1]
        pos = {x: left + 24 * S + (right - left - 48 * S) * (x - lo_x) / (hi_x - lo_x) for x in xs}
    else:
        pos = {x: left + (right - left) * (i + 0.5) / len(xs) for i, x in enumerate(xs)}
    y_lo, y_hi, tick = _y_range([v for s in series for v in (*s["lo"], *s["hi"], *s["y"])])

    def ypos(y):
        return bottom - (bottom - top) * (y - y_lo) / (y_hi - y_lo)

    d.text(((left + right) / 2, 14 * S), title, fill="black", font=font, anchor="mt")
    decimals = 3 if tick < 0.01 else 2 if tick < 0.1 else 1
    for i in range(round((y_hi - y_lo) / tick) + 1):  # y grid and ticks
        y = y_lo + i * tick
        d.line([(left, ypos(y)), (right, ypos(y))], fill=(225, 225, 225), width=S)
        d.line([(left - 5 * S, ypos(y)), (left, ypos(y))], fill="black", width=S)
        d.text((left - 8 * S, ypos(y)), f"{y:.{decimals}f}", fill="black", font=small, anchor="rm")
    last_end = -math.inf  # x labels that would overlap the previous one are left out (the tick stays)
    for x in xs:
        d.line([(pos[x], bottom), (pos[x], bottom + 5 * S)], fill="black", width=S)
        half = d.textlength(str(x), font=small) / 2
        if pos[x] - half > last_end + 6 * S:
            d.text((pos[x], bottom + 8 * S), str(x), fill="black", font=small, anchor="mt")
            last_end = pos[x] + half
    d.rectangle([left, top, right, bottom], outline="black", width=S)
    d.text(((left + right) / 2, h - 22 * S), xlabel, fill="black", font=font, anchor="mm")
    label_img = Image.new("RGB", (bottom - top, 24 * S), "white")
    ImageDraw.Draw(label_img).text(((bottom - top) / 2, 12 * S), ylabel, fill="black", font=font, anchor="mm")
    img.paste(label_img.rotate(90, expand=True), (8 * S, top))

    n, r = len(series), 4 * S
    for j, s in enumerate(series):
        color = PALETTE[j % len(PALETTE)]
        dodge = (j - (n - 1) / 2) * 5 * S if n > 1 else 0.0  # side by side where bars overlap
        pts = [(pos[x] + dodge, ypos(y)) for x, y in zip(s["x"], s["y"])]
        for (px, _), lo, hi in zip(pts, s["lo"], s["hi"]):
            if hi > lo:
                d.line([(px, ypos(lo)), (px, ypos(hi))], fill=color, width=2 * S)
                for yb in (lo, hi):
                    d.line([(px - r, ypos(yb)), (px + r, ypos(yb))], fill=color, width=2 * S)
        if len(pts) > 1:
            d.line(pts, fill=color, width=2 * S, joint="curve")
        for px, py in pts:
            d.ellipse([px - r, py - r, px + r, py + r], fill=color, outline="black", width=S)
        ly = top + (4 + 22 * j) * S
        d.line([(right + 14 * S, ly + 8 * S), (right + 40 * S, ly + 8 * S)], fill=color, width=3 * S)
        d.ellipse([right + 23 * S, ly + 4 * S, right + 31 * S, ly + 12 * S], fill=color, outline="black", width=S)
        d.text((right + 48 * S, ly + 8 * S), s["label"], fill="black", font=small, anchor="lm")
    return img.resize(size, Image.LANCZOS)


def plot_specs(rows: Sequence[dict], n_episodes: int) -> list[dict]:
    """What to draw: for each axis with more than one value, the series of the other settings' combinations."""
    specs = []
    varying = [k for k in SETTING_KEYS if len({r[k] for r in rows}) > 1]
    n_seeds = len({r["seed"] for r in rows})
    for axis, (xlabel, numeric) in PLOT_AXES.items():
        if axis not in varying:
            continue
        others = [k for k in SETTING_KEYS if k != axis]
        label_keys = [k for k in varying if k != axis]
        groups: dict[tuple, dict] = {}
        for r in rows:
            g = groups.setdefault(tuple(r[k] for k in others), {})
            g.setdefault(r[axis], []).append(r["mean_score"])
        series = []
        for key, by_x in groups.items():
            s = dict(zip(others, key))
            xs = sorted(by_x)
            series.append(
                {
                    "label": setting_label(s, label_keys) if label_keys else f"mean of {n_seeds} seed(s)",
                    "x": xs,
                    "y": [float(np.mean(by_x[x])) for x in xs],
                    "lo": [float(np.min(by_x[x])) for x in xs],
                    "hi": [float(np.max(by_x[x])) for x in xs],
                }
            )
        note = ""
        if len(series) > MAX_SERIES:
            note = f"; top {MAX_SERIES} of {len(series)} lines"
            series = sorted(series, key=lambda s: -float(np.mean(s["y"])))[:MAX_SERIES]
        bars = f"mean of {n_seeds} seeds, bars min-max" if n_seeds > 1 else "1 seed"
        specs.append(
            {
                "file": f"score_vs_{axis}.png",
                "title": f"Push-T (MJX) mean score vs {AXIS_TITLES[axis]}: {n_episodes} episodes, {bars}{note}",
                "xlabel": xlabel,
                "numeric_x": numeric,
                "series": series,
            }
        )
    return specs


def write_plots(rows: Sequence[dict], out_dir: Path, n_episodes: int) -> list[Path]:
    paths = []
    for spec in plot_specs(rows, n_episodes):
        img = plot_series(spec["series"], spec["title"], spec["xlabel"], "mean score", spec["numeric_x"])
        path = out_dir / spec["file"]
        _atomic(path, lambda tmp, img=img: img.save(tmp, format="PNG"))
        paths.append(path)
    return paths


# Video ---------------------------------------------------------------------------------------------------------------


def _banner(lines: Sequence[str], width: int, height: int = BANNER_H) -> np.ndarray:
    """White text on dark grey, two lines, the font shrunk until the longer line fits the width."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), (30, 30, 30))
    d = ImageDraw.Draw(img)
    size = 15
    while size > 8 and max(d.textlength(t, font=_font(size)) for t in lines) > width - 12:
        size -= 1
    for i, t in enumerate(lines):
        d.text((6, height * (2 * i + 1) / (2 * len(lines))), t, fill="white", font=_font(size), anchor="lm")
    return np.asarray(img)


def write_grid_video(
    cache: RolloutCache,
    params_by_step: Mapping[int, Any],
    init_states,
    rows: Sequence[dict],
    path: Path,
    episodes: int,
    fps: int = 10,
) -> list[dict]:
    """Re-runs the best and the worst setting (first seed) with frames; tiles `episodes` episodes of each.

    One row of tiles per setting, captioned with the setting and the mean score of the episodes shown.
    Returns [{setting..., "seed", "video_score"}] for the settings shown.
    """
    from envs.pusht_reference import write_video

    best, worst = best_and_worst(rows)
    shown, strips = [], []
    for name, s in (("best", best), ("worst", worst)) if best is not worst else (("only", best),):
        params = params_by_step[s["step"]]
        params = params() if callable(params) else params
        seed = s["seeds"][0]
        rng = jax.random.PRNGKey(seed)
        fn, _ = cache.get(
            params,
            init_states,
            rng,
            s["action_steps"],
            s["latency_steps"],
            s["sampler"],
            s["sampler_steps"],
            episodes,
        )
        out = fn(params, init_states, rng)
        frames = np.asarray(out["frames"])  # (T+1, k, H, W, 3)
        score = float(np.asarray(out["reward"])[:episodes].max(axis=1).mean())
        strip = np.concatenate(list(frames.transpose(1, 0, 2, 3, 4)), axis=2)  # (T+1, H, k*W, 3)
        caption = (
            f"{name}: {setting_label(s)} seed={seed}",
            f"score {s['mean_score']:.3f} (over seeds), these {episodes}: {score:.3f}",
        )
        banner = np.broadcast_to(_banner(caption, strip.shape[2]), (strip.shape[0], BANNER_H, strip.shape[2], 3))
        strips.append(np.concatenate([banner, strip], axis=1))
        shown.append({**{k: s[k] for k in SETTING_KEYS}, "which": name, "seed": seed, "video_score": score})
    video = np.concatenate(strips, axis=1)
    write_video(list(video), path, fps=fps)
    return shown


# Command ------------------------------------------------------------------------------------------------------------


def parse_list(flag: str, text: str | None, kind=int) -> list | None:
    """'1,2,4' -> [1, 2, 4]; None or '' -> None. Raises ValueError naming the flag."""
    if text is None or str(text).strip() == "":
        return None
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    try:
        return [kind(t) for t in items]
    except ValueError:
        raise ValueError(f"--{flag}={text}: expected comma-separated {'integers' if kind is int else 'values'}")


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}: {d.device_kind}" + (f" (x{jax.device_count()})" if jax.device_count() > 1 else "")


def _same_policy(a: DiffusionPolicy, b: DiffusionPolicy) -> bool:
    if set(a.stats) != set(b.stats):
        return False
    for k in a.stats:
        if set(a.stats[k]) != set(b.stats[k]) or not all(
            np.array_equal(np.asarray(a.stats[k][f]), np.asarray(b.stats[k][f])) for f in a.stats[k]
        ):
            return False
    return all(
        getattr(a, f.name) == getattr(b, f.name)
        for f in dataclasses.fields(a)
        if f.name not in ("stats", "schedule")
    ) and np.array_equal(np.asarray(a.schedule.betas), np.asarray(b.schedule.betas))


def run_sweep(
    workdir: str | Path,
    checkpoints: str = "all",
    seeds: Sequence[int] = (0,),
    action_steps: Sequence[int] | None = None,
    latency_steps: Sequence[int] = (0,),
    samplers: Sequence[str] | None = None,
    sampler_steps: Sequence[int] | None = None,
    num_episodes: int | None = None,
    max_steps: int | None = None,
    video_episodes: int = 4,
    out_dir: str | Path | None = None,
    progress: bool = False,
) -> dict:
    """The command without flags: loads the checkpoints, evaluates the grid, writes every output. -> the document."""
    from dp_jax import checkpoint
    from dp_jax.evaluate import load_policy
    from envs.pusht_mjx import physics, task

    workdir = Path(workdir)
    out_dir = Path(out_dir) if out_dir else workdir / "sweep"
    ckpt = checkpoint.Checkpointer(workdir, read_only=True)
    available = sorted(ckpt.all_steps())
    ckpt.close()
    if not available:
        raise ValueError(f"--workdir={workdir}: no checkpoint found")
    if checkpoints in ("all", "", None):
        steps = available
    elif checkpoints == "latest":
        steps = available[-1:]
    else:
        steps = parse_list("checkpoints", checkpoints)
        missing = [s for s in steps if s not in available]
        if missing:
            raise ValueError(
                f"--checkpoints: no checkpoint at step {', '.join(map(str, missing))} in {workdir} "
                f"(have: {', '.join(map(str, available))})"
            )
    policy, params0, config, _ = load_policy(workdir, steps[0])
    if config.task != "pusht":
        raise ValueError(f"--workdir={workdir}: sweeps run in MJX Push-T, but this policy is for {config.task!r}")
    grid = validate_grid(policy, steps, seeds, action_steps, latency_steps, samplers, sampler_steps)
    num_episodes = num_episodes or config.eval.num_episodes
    num_steps = max_steps or config.eval.max_steps
    if num_episodes < 1:
        raise ValueError(f"--num_episodes={num_episodes}: must be >= 1")
    if num_steps < 1:
        raise ValueError(f"--max_steps={num_steps}: must be >= 1")
    if not 0 <= video_episodes <= num_episodes:
        raise ValueError(f"--video_episodes={video_episodes}: must be in [0, --num_episodes={num_episodes}]")

    def loader(step):
        def load():
            p, params, _, _ = load_policy(workdir, step)
            if not _same_policy(p, policy):
                raise ValueError(
                    f"--checkpoints: checkpoint {step} has another policy (config or normalizer statistics) than "
                    f"checkpoint {steps[0]}; sweep them separately"
                )
            return params

        return load

    params_by_step = {s: (params0 if s == steps[0] else loader(s)) for s in grid.steps}
    first_seed = int(config.eval.first_seed)
    init_states = physics.reset_from_seeds(list(range(first_seed, first_seed + num_episodes)))
    env = task.pusht_env(config.obs_type)
    cache = RolloutCache(policy, env, num_steps)
    doc = {
        "workdir": str(workdir),
        "env": "pusht_mjx",
        "task": config.task,
        "obs_type": config.obs_type,
        "device": device_name(),
        "jax_version": jax.__version__,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "n_episodes": num_episodes,
        "num_steps": num_steps,
        "first_init_seed": first_seed,
        "n_obs_steps": policy.n_obs_steps,
        "horizon": policy.horizon,
        "grid": grid.as_dict(),
        "complete": False,
        "compiles": 0,
        "total_wall_s": 0.0,
        "rows": [],
    }
    t0 = time.time()
    json_path = out_dir / "sweep.json"

    def save():
        doc.update(compiles=cache.compiles, total_wall_s=time.time() - t0)
        write_text(json_path, json.dumps(doc, indent=1))

    def on_row(row):
        doc["rows"].append(row)
        save()

    evaluate_grid(
        policy,
        params_by_step,
        env,
        init_states,
        num_steps,
        grid.seeds,
        grid.action_steps,
        grid.latency_steps,
        grid.samplers,
        grid.sampler_steps,
        progress=progress,
        on_row=on_row,
        cache=cache,
    )
    rows = doc["rows"]
    best, worst = best_and_worst(rows)
    doc["best"], doc["worst"] = best, worst
    doc["plots"] = [p.name for p in write_plots(rows, out_dir, num_episodes)]
    if video_episodes:
        doc["video"] = {"file": "grid.mp4", "episodes": video_episodes}
        doc["video"]["settings"] = write_grid_video(
            cache, params_by_step, init_states, rows, out_dir / "grid.mp4", video_episodes
        )
    doc["complete"] = True
    save()
    write_text(out_dir / "sweep.md", markdown_report(doc))
    # Plots and a video an earlier sweep left in this directory would no longer match sweep.json.
    stale = [p for p in out_dir.glob("score_vs_*.png") if p.name not in doc["plots"]]
    stale += [out_dir / "grid.mp4"] if not video_episodes and (out_dir / "grid.mp4").exists() else []
    for p in stale:
        p.unlink()
    return doc


def main(argv):
    from absl import app, flags

    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    f = flags.FLAGS
    if not f.workdir:
        raise app.UsageError("--workdir is required")
    out = Path(f.out) if f.out else Path(f.workdir) / "sweep"
    doc = run_sweep(
        f.workdir,
        checkpoints=f.checkpoints,
        seeds=parse_list("seeds", f.seeds) or [0],
        action_steps=parse_list("action_steps", f.action_steps),
        latency_steps=parse_list("latency_steps", f.latency_steps) or [0],
        samplers=parse_list("sampler", f.sampler, str),
        sampler_steps=parse_list("sampler_steps", f.sampler_steps),
        num_episodes=f.num_episodes,
        max_steps=f.max_steps,
        video_episodes=f.video_episodes,
        out_dir=out,
        progress=sys.stderr.isatty() or os.environ.get("DP_JAX_PROGRESS") == "1",
    )
    b, w = doc["best"], doc["worst"]
    print(
        f"{len(doc['rows'])} cells ({doc['n_episodes']} episodes each, {doc['compiles']} compiled programs) "
        f"in {doc['total_wall_s']:.1f} s on {doc['device']}"
    )
    print(f"best:  {setting_label(b)}: mean score {b['mean_score']:.3f} over {len(b['seeds'])} seed(s)")
    print(f"worst: {setting_label(w)}: mean score {w['mean_score']:.3f} over {len(w['seeds'])} seed(s)")
    print(f"results: {out / 'sweep.json'}, {out / 'sweep.md'}")
    for p in doc["plots"]:
        print(f"plot: {out / p}")
    if "video" in doc:
        print(f"video: {out / 'grid.mp4'}")


if __name__ == "__main__":
    from absl import flags

    from dp_jax import cli

    flags.DEFINE_string("workdir", None, "Training directory holding checkpoints/.")
    flags.DEFINE_string("checkpoints", "all", "'all', 'latest' or comma-separated training steps.")
    flags.DEFINE_string("seeds", "0", "Comma-separated rollout seeds (the PRNG seed of the sampling noise).")
    flags.DEFINE_string(
        "action_steps", None, "Comma-separated Ta, actions executed per policy call (default: the config's)."
    )
    flags.DEFINE_string("latency_steps", "0", "Comma-separated observation latencies in control steps.")
    flags.DEFINE_string("sampler", None, "Comma-separated samplers, ddpm and/or ddim (default: the config's).")
    flags.DEFINE_string("sampler_steps", None, "Comma-separated denoising steps (default: the config's).")
    flags.DEFINE_integer("num_episodes", None, "Episodes per cell (default: the config's eval.num_episodes).")
    flags.DEFINE_integer("max_steps", None, "Env steps per episode (default: the config's eval.max_steps).")
    flags.DEFINE_integer("video_episodes", 4, "Episodes of the best and worst setting in grid.mp4 (0: no video).")
    flags.DEFINE_string("out", None, "Output directory (default: WORKDIR/sweep).")
    cli.run(main)
