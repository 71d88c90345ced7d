r"""Combine one GPU run's dp_jax and PyTorch measurements into benchmarks/results/perf_<card>.json.

  python benchmarks/perf_report.py --jax=jax.json --torch=torch.json [--latency=infer_latency.json] \
      [--limits=benchmarks/results/limits.json] --commit=SHA --out_dir=benchmarks/results

Inputs: `benchmarks/train_throughput.py --out` (dp_jax training rows), `benchmarks/torch_baseline/bench.py --out`
(the baseline's training rows, one per precision mode; several files, e.g. eager and torch.compile modes run in two
calls on one machine, are joined), `benchmarks/infer_latency.py --out` (batch-1 latency; without it dp_jax's
latency fields are None) and `benchmarks/count_limits.py`'s floors. The dp_jax and PyTorch files must come from
the same card (the same run); ratios are only taken there. One row per config measured by both:

  dp_jax_samples_per_s         the fastest dp_jax dtype
  baseline_samples_per_s       PyTorch at its default precision (mode eager_fp32)
  baseline_best_samples_per_s  the fastest PyTorch mode that ran
  baseline_gpu_busy_fraction   kernel time / wall time of the default-precision step (bench.py --gpu_busy;
                               None if not measured): well under 1, the baseline waits on the host
  train_speedup_vs_default / _vs_best   the ratios
  floor_ms, fraction_of_floor  counted floor per step / dp_jax's ms per step (1.0: at the floor)
  mfu                          counted training FLOPs per second / the limits file's bf16 matrix rate
and the two-view 96x96 DDIM-16 batch-1 latency: dp_jax's fastest p50 with its row's weight-stream floor and the
fraction of it (infer_latency.py's `floor_ms`; None for older files), the baseline's at default precision and its
fastest mode (e.g. a CUDA graph in bf16), and the two speedups; and the same for the batch-256 DDIM-16
throughput (actions/s, the evaluation setting), with dp_jax's fraction of its call's floor.
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# train_throughput.py variants -> the config names of torch_baseline and limits.json.
CONFIG_NAMES = {
    "keypoint": "pusht_keypoint_cnn",
    "image": "pusht_image_cnn",
    "two_view": "robomimic_two_view_image_cnn",
    "keypoint_transformer": "pusht_keypoint_transformer",
    "image_transformer": "pusht_image_transformer",
}
DEFAULT_MODE = "eager_fp32"


def card_slug(device: str) -> str:
    """'NVIDIA H100 80GB HBM3' -> 'h100'; 'NVIDIA H200' -> 'h200'."""
    m = re.search(r"\b([A-Z]\d{2,4})\b", device)
    return (m.group(1) if m else re.sub(r"\W+", "_", device)).lower()


def perf_rows(jax_result: dict, torch_result: dict, limits: dict) -> list[dict]:
    """One row per config that both dp_jax and the baseline measured (see the module docstring)."""
    floors = {r["config"]: r for r in limits["rows"]}
    peak = limits["assumptions"]["bf16_flops_per_s"]
    rows = []
    for variant, name in CONFIG_NAMES.items():
        ours = [r for r in jax_result["rows"] if r["variant"] == variant]
        theirs = [r for r in torch_result["train_rows"] if r["config"] == name and r.get("samples_per_s")]
        default = [r for r in theirs if r["mode"] == DEFAULT_MODE]
        if not ours or not default:
            continue
        best_ours = max(ours, key=lambda r: r["samples_per_s"])
        best_theirs = max(theirs, key=lambda r: r["samples_per_s"])
        ms = best_ours["ms_per_step"]
        floor = floors.get(name)
        rows.append(
            {
                "config": name,
                "dp_jax_dtype": best_ours["dtype"],
                "dp_jax_samples_per_s": best_ours["samples_per_s"],
                "dp_jax_ms_per_step": ms,
                "baseline_samples_per_s": default[0]["samples_per_s"],
                "baseline_best_samples_per_s": best_theirs["samples_per_s"],
                "baseline_best_mode": best_theirs["mode"],
                "baseline_gpu_busy_fraction": default[0].get("gpu_busy_fraction"),
                "train_speedup_vs_default": best_ours["samples_per_s"] / default[0]["samples_per_s"],
                "train_speedup_vs_best": best_ours["samples_per_s"] / best_theirs["samples_per_s"],
                "floor_ms": floor["train_floor_ms"] if floor else None,
                "fraction_of_floor": floor["train_floor_ms"] / ms if floor else None,
                "mfu": floor["train_flops_per_step"] / (ms * 1e-3) / peak if floor else None,
            }
        )
    return rows


def two_view_ddim16_rows(latency: dict | None) -> list[dict]:
    """infer_latency.py's rows of the two-view 96x96 policy with DDIM 16 steps (none without a file)."""
    rows = latency["rows"] if latency else []
    return [r for r in rows if r["image_size"] == [96, 96] and r["sampler"] == "ddim" and r["steps"] == 16]


def baseline_two_view_ddim16_rows(torch_result: dict, kind: str, figure: str) -> list[dict]:
    """bench.py's two-view DDIM-16 inference rows of one kind ("latency" or "throughput") that have `figure`."""
    return [
        r
        for r in torch_result.get("infer_rows", [])
        if r["config"] == "robomimic_two_view_image_cnn"
        and r["kind"] == kind
        and r["sampler"] == "ddim16"
        and r.get(figure)
    ]


def two_view_row(latency: dict | None) -> dict | None:
    """The fastest batch-1 row (by p50) of the two-view 96x96 policy with DDIM 16 steps."""
    rows = two_view_ddim16_rows(latency)
    return min(rows, key=lambda r: r["p50_ms"]) if rows else None


def baseline_two_view_latency(torch_result: dict) -> dict:
    """The baseline's batch-1 two-view DDIM-16 p50 (ms) at default precision and in its fastest mode."""
    rows = baseline_two_view_ddim16_rows(torch_result, "latency", "p50_ms")
    default = [r["p50_ms"] for r in rows if r["mode"] == DEFAULT_MODE]
    best = min(rows, key=lambda r: r["p50_ms"]) if rows else None
    return {
        "baseline_infer_p50_ms_two_view_ddim16": default[0] if default else None,
        "baseline_best_infer_p50_ms_two_view_ddim16": best["p50_ms"] if best else None,
        "baseline_best_infer_mode": best["mode"] if best else None,
    }


def throughput(latency: dict | None, torch_result: dict) -> dict:
    """Batch-256 (evaluation) DDIM-16 actions/s of the two-view 96x96 policy: dp_jax's fastest row with its floor,
    the baseline's at default precision and in its fastest mode, and the two speedups."""
    ours = [r for r in two_view_ddim16_rows(latency) if r.get("throughput_actions_per_s")]
    theirs = baseline_two_view_ddim16_rows(torch_result, "throughput", "actions_per_s")
    fastest = max(ours, key=lambda r: r["throughput_actions_per_s"]) if ours else None
    rate = fastest["throughput_actions_per_s"] if fastest else None
    default = [r["actions_per_s"] for r in theirs if r["mode"] == DEFAULT_MODE]
    default = default[0] if default else None
    best = max((r["actions_per_s"] for r in theirs), default=None)
    return {
        "throughput_actions_per_s_two_view_ddim16": rate,
        "throughput_fraction_of_floor_two_view_ddim16": fastest and fastest.get("throughput_fraction_of_floor"),
        "baseline_throughput_actions_per_s_two_view_ddim16": default,
        "baseline_best_throughput_actions_per_s_two_view_ddim16": best,
        "throughput_speedup_vs_default": rate / default if rate and default else None,
        "throughput_speedup_vs_best": rate / best if rate and best else None,
    }


def join_torch(results: list[dict]) -> dict:
    """Several bench.py result files of one card -> one, with every file's training rows."""
    devices = {r["device"] for r in results}
    if len(devices) > 1:
        raise ValueError(f"the --torch files come from different cards: {sorted(devices)}")
    return {
        **results[0],
        "train_rows": [row for r in results for row in r["train_rows"]],
        "infer_rows": [row for r in results for row in r.get("infer_rows", [])],
    }


def report(jax_result: dict, torch_result: dict, latency: dict | None, limits: dict, commit: str) -> dict:
    if jax_result["device"] != torch_result["device"]:
        raise ValueError(
            f"dp_jax ran on {jax_result['device']!r} and the baseline on {torch_result['device']!r}: "
            "ratios need both from the same card (the same run)"
        )
    latency = latency if latency and latency["device"] == jax_result["device"] else None  # ratios need one card
    fastest = two_view_row(latency)
    p50 = fastest["p50_ms"] if fastest else None
    floor = fastest.get("floor_ms") if fastest else None  # infer_latency.py rows since session 47
    baseline = baseline_two_view_latency(torch_result)
    default, best = (
        baseline["baseline_infer_p50_ms_two_view_ddim16"],
        baseline["baseline_best_infer_p50_ms_two_view_ddim16"],
    )
    return {
        "device": jax_result["device"],
        "jax_version": jax_result["jax_version"],
        "torch_version": torch_result["torch_version"],
        "date": datetime.date.today().isoformat(),
        "commit": commit,
        "floors": f"counted by benchmarks/count_limits.py ({limits['device']})",
        "rows": perf_rows(jax_result, torch_result, limits),
        "infer_p50_ms_two_view_ddim16": p50,
        "infer_floor_ms_two_view_ddim16": floor,
        "infer_fraction_of_floor_two_view_ddim16": floor / p50 if floor else None,
        **baseline,
        "infer_speedup_vs_default": default / p50 if p50 and default else None,
        "infer_speedup_vs_best": best / p50 if p50 and best else None,
        **throughput(latency, torch_result),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jax", required=True, help="benchmarks/train_throughput.py --out JSON")
    p.add_argument("--torch", required=True, nargs="+", help="benchmarks/torch_baseline/bench.py --out JSON(s)")
    p.add_argument(
        "--latency",
        default=None,
        help="benchmarks/infer_latency.py --out JSON (same run); none: no dp_jax latency",
    )
    p.add_argument("--limits", default=str(ROOT / "benchmarks" / "results" / "limits.json"))
    p.add_argument("--commit", default="unknown")
    p.add_argument("--note", default="", help="How the inputs were run (calls, machine), kept in the output.")
    p.add_argument("--out_dir", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args(argv)
    inputs = {}
    for key in ("jax", "torch", "latency", "limits"):
        paths = getattr(args, key)
        if paths is None:
            inputs[key] = None
            continue
        loaded = []
        for path in map(Path, paths if isinstance(paths, list) else [paths]):
            try:
                loaded.append(json.loads(path.read_text()))
            except (OSError, json.JSONDecodeError) as e:
                sys.exit(f"--{key}={path}: {e}")
        inputs[key] = loaded if key == "torch" else loaded[0]
    try:
        torch_result = join_torch(inputs["torch"])
        result = report(inputs["jax"], torch_result, inputs["latency"], inputs["limits"], args.commit)
    except ValueError as e:
        sys.exit(f"error: {e}")
    if args.note:
        result["note"] = args.note
    out = Path(args.out_dir) / f"perf_{card_slug(result['device'])}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out)
    for r in result["rows"]:
        print(
            f"{r['config']:28s} dp_jax {r['dp_jax_samples_per_s']:9.0f}  "
            f"baseline {r['baseline_samples_per_s']:9.0f} "
            f"(best {r['baseline_best_samples_per_s']:9.0f})  x{r['train_speedup_vs_default']:.1f} / "
            f"x{r['train_speedup_vs_best']:.1f}  floor fraction {r['fraction_of_floor'] or float('nan'):.2f}"
        )
    if result["infer_speedup_vs_best"]:
        print(
            f"two-view DDIM-16 batch 1: dp_jax p50 {result['infer_p50_ms_two_view_ddim16']:.2f} ms  "
            f"x{result['infer_speedup_vs_default']:.1f} / x{result['infer_speedup_vs_best']:.1f} "
            f"(baseline {result['baseline_best_infer_mode']} {result['baseline_best_infer_p50_ms_two_view_ddim16']:.1f} ms)"
        )
    if result["throughput_speedup_vs_best"]:
        print(
            f"two-view DDIM-16 batch-256: dp_jax {result['throughput_actions_per_s_two_view_ddim16']:.0f} actions/s  "
            f"x{result['throughput_speedup_vs_default']:.1f} / x{result['throughput_speedup_vs_best']:.1f}"
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
