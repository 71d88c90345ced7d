"""benchmarks/perf_report.py: ratios, floor fractions and MFU from hand-made inputs; one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import perf_report

ROOT = Path(__file__).resolve().parents[1]
CARD = "NVIDIA H100 80GB HBM3"
JAX = {
    "device": CARD,
    "jax_version": "0.11.2",
    "rows": [
        {"variant": "keypoint", "dtype": "float32", "ms_per_step": 8.0, "samples_per_s": 32000.0},
        {"variant": "keypoint", "dtype": "bfloat16", "ms_per_step": 4.0, "samples_per_s": 64000.0},
        {"variant": "image", "dtype": "bfloat16", "ms_per_step": 10.0, "samples_per_s": 6400.0},
    ],
}
TORCH = {
    "device": CARD,
    "torch_version": "2.11.0",
    "train_rows": [
        {"config": "pusht_keypoint_cnn", "mode": "eager_fp32", "samples_per_s": 8000.0, "gpu_busy_fraction": 0.4},
        {"config": "pusht_keypoint_cnn", "mode": "compile", "samples_per_s": 16000.0},
        {"config": "pusht_keypoint_cnn", "mode": "bf16_autocast", "error": "boom"},
        {"config": "pusht_image_cnn", "mode": "compile", "samples_per_s": 1000.0},  # no default-precision row
    ],
    "infer_rows": [  # batch 256 ("throughput") and other samplers are not the two-view DDIM-16 latency
        dict(config="robomimic_two_view_image_cnn", mode=mode, kind=kind, sampler=sampler, p50_ms=p50)
        for mode, kind, sampler, p50 in [
            ("eager_fp32", "latency", "ddim16", 90.0),
            ("cudagraph_bf16", "latency", "ddim16", 36.0),
            ("cudagraph_bf16", "throughput", "ddim16", 20.0),
            ("cudagraph_fp32", "latency", "ddim10", 25.0),
        ]
    ]
    + [  # batch-256 throughput: actions/s per mode
        {
            "config": "robomimic_two_view_image_cnn",
            "mode": m,
            "kind": "throughput",
            "sampler": "ddim16",
            "actions_per_s": a,
        }
        for m, a in [("eager_fp32", 5000.0), ("cudagraph_bf16", 10000.0)]
    ],
}
LIMITS = {
    "device": "counted",
    "assumptions": {"bf16_flops_per_s": 1e15},
    "rows": [{"config": "pusht_keypoint_cnn", "train_floor_ms": 1.0, "train_flops_per_step": 2e12}],
}
LATENCY = {
    "device": CARD,
    "rows": [
        {"image_size": [96, 96], "sampler": "ddim", "steps": 16, "p50_ms": 7.5},
        {"image_size": [96, 96], "sampler": "ddim", "steps": 16, "p50_ms": 4.5, "floor_ms": 1.5},
        {
            "image_size": [96, 96],
            "sampler": "ddim",
            "steps": 16,
            "p50_ms": 6.0,
            "throughput_actions_per_s": 4e4,
            "throughput_fraction_of_floor": 0.25,
        },
        {"image_size": [96, 96], "sampler": "ddim", "steps": 16, "p50_ms": 6.5, "throughput_actions_per_s": 3e4},
        {"image_size": [96, 96], "sampler": "ddim", "steps": 10, "p50_ms": 3.0},
        {"image_size": [240, 320], "sampler": "ddim", "steps": 16, "p50_ms": 4.0},
    ],
}


def test_rows_take_the_fastest_dtype_the_default_and_best_baseline_and_the_floor():
    result = perf_report.report(JAX, TORCH, LATENCY, LIMITS, "abc")
    (row,) = result["rows"]  # image: the baseline has no default-precision row, so no ratio is taken
    assert row["config"] == "pusht_keypoint_cnn" and row["dp_jax_dtype"] == "bfloat16"
    assert row["train_speedup_vs_default"] == pytest.approx(64000 / 8000)
    assert row["train_speedup_vs_best"] == pytest.approx(64000 / 16000) and row["baseline_best_mode"] == "compile"
    assert row["fraction_of_floor"] == pytest.approx(1.0 / 4.0)
    assert row["baseline_gpu_busy_fraction"] == 0.4  # the default-precision row's, not the best mode's
    assert row["mfu"] == pytest.approx(2e12 / 4e-3 / 1e15)
    assert result["infer_p50_ms_two_view_ddim16"] == 4.5  # the fastest 96x96 DDIM-16 row, with its floor
    assert result["infer_floor_ms_two_view_ddim16"] == 1.5
    assert result["infer_fraction_of_floor_two_view_ddim16"] == pytest.approx(1.5 / 4.5)
    assert result["baseline_infer_p50_ms_two_view_ddim16"] == 90.0
    assert result["baseline_best_infer_mode"] == "cudagraph_bf16"
    assert result["infer_speedup_vs_default"] == pytest.approx(20.0)
    assert result["infer_speedup_vs_best"] == pytest.approx(8.0)
    assert result["throughput_actions_per_s_two_view_ddim16"] == 4e4  # the fastest throughput row, its floor
    assert result["throughput_fraction_of_floor_two_view_ddim16"] == 0.25
    assert result["baseline_best_throughput_actions_per_s_two_view_ddim16"] == 10000.0
    assert result["throughput_speedup_vs_default"] == pytest.approx(8.0)
    assert result["throughput_speedup_vs_best"] == pytest.approx(4.0)
    assert result["torch_version"] == "2.11.0" and result["commit"] == "abc"
    assert perf_report.card_slug(CARD) == "h100" and perf_report.card_slug("NVIDIA H200") == "h200"


def test_different_cards_and_unreadable_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(ValueError, match="same card"):
        perf_report.report(JAX, dict(TORCH, device="NVIDIA H200"), LATENCY, LIMITS, "abc")
    paths = {}
    for name, obj in (("jax", JAX), ("torch", TORCH), ("latency", LATENCY), ("limits", LIMITS)):
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(obj))
    paths["torch"].write_text("{not json")
    args = [f"--{k}={v}" for k, v in paths.items()] + [f"--out_dir={tmp_path / 'out'}"]
    r = subprocess.run(
        [sys.executable, "benchmarks/perf_report.py", *args], check=False, cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and str(paths["torch"]) in r.stderr
    assert not (tmp_path / "out").exists()
    paths["torch"].write_text(json.dumps(TORCH))
    r = subprocess.run(
        [sys.executable, "benchmarks/perf_report.py", *args], check=False, cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    written = json.loads((tmp_path / "out" / "perf_h100.json").read_text())
    assert written["rows"][0]["train_speedup_vs_default"] == pytest.approx(8.0)


def test_torch_files_of_one_card_are_joined_and_of_two_cards_refused(tmp_path):
    eager = dict(TORCH, train_rows=[r for r in TORCH["train_rows"] if r["mode"] == "eager_fp32"])
    compiled = dict(TORCH, train_rows=[r for r in TORCH["train_rows"] if r["mode"] != "eager_fp32"])
    joined = perf_report.join_torch([eager, compiled])
    (row,) = perf_report.report(JAX, joined, LATENCY, LIMITS, "abc")["rows"]
    assert row["baseline_samples_per_s"] == 8000.0 and row["baseline_best_mode"] == "compile"
    with pytest.raises(ValueError, match="different cards"):
        perf_report.join_torch([eager, dict(compiled, device="NVIDIA H200")])
    paths = []
    for i, obj in enumerate((JAX, eager, compiled, LATENCY, LIMITS)):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(obj))
    args = [f"--jax={paths[0]}", "--torch", str(paths[1]), str(paths[2]), f"--latency={paths[3]}"]
    args += [f"--limits={paths[4]}", f"--out_dir={tmp_path}"]
    r = subprocess.run(
        [sys.executable, "benchmarks/perf_report.py", *args], check=False, cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    written = json.loads((tmp_path / "perf_h100.json").read_text())
    assert written["rows"][0]["train_speedup_vs_best"] == pytest.approx(64000 / 16000)


def test_report_without_a_latency_file_keeps_the_baseline_latency(tmp_path):
    result = perf_report.report(JAX, TORCH, None, LIMITS, "abc")
    assert result["infer_p50_ms_two_view_ddim16"] is None and result["infer_speedup_vs_best"] is None
    assert result["infer_fraction_of_floor_two_view_ddim16"] is None
    assert (
        result["throughput_actions_per_s_two_view_ddim16"] is None and result["throughput_speedup_vs_best"] is None
    )
    assert result["baseline_throughput_actions_per_s_two_view_ddim16"] == 5000.0
    assert result["baseline_infer_p50_ms_two_view_ddim16"] == 90.0
    assert result["baseline_best_infer_p50_ms_two_view_ddim16"] == 36.0
    paths = []
    for i, obj in enumerate((JAX, TORCH, LIMITS)):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(obj))
    args = [f"--jax={paths[0]}", f"--torch={paths[1]}", f"--limits={paths[2]}", f"--out_dir={tmp_path}"]
    r = subprocess.run(
        [sys.executable, "benchmarks/perf_report.py", *args], check=False, cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "perf_h100.json").read_text())["infer_p50_ms_two_view_ddim16"] is None
