"""The command line end to end: simulate, reproduce (experiment preset), bench, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from PIL import Image

from trackloop import __version__
from trackloop.cli import main


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_simulate_json_matches_the_closed_form(capsys):
    # pure-translation residual of 100 mm along z at N = 30 deg: |t_perp| = 100 sqrt(2/3),
    # factor 2 sin(15 deg) per move: the closed form gives the iteration count.
    code, out, _ = run_cli(["simulate", "--calibration-error-deg", "30", "--json"], capsys)
    assert code == 0
    res = json.loads(out)
    assert set(res) == {
        "converged", "iterations", "final_mm", "final_deg", "stop_reason", "reasons"
    }
    f, t_perp = 2 * np.sin(np.radians(15)), 100 * np.sqrt(2 / 3)
    expected = next(k for k in range(1, 101) if f**k * t_perp < 0.8)
    assert res == {
        "converged": True,
        "iterations": expected,
        "final_mm": pytest.approx(f**expected * t_perp, rel=1e-9),
        "final_deg": pytest.approx(0.0, abs=1e-9),
        "stop_reason": "converged",
        "reasons": {},
    }


def test_simulate_every_option_is_used(capsys):
    args = [
        "simulate",
        "--calibration-error-deg",
        "20",
        "--calibration-error-axis",
        "0,0,1",
        "--b0-rot-deg",
        "5",
        "--b0-rot-axis",
        "1,0,0",
        "--b0-trans-mm",
        "10",
        "--b0-trans-dir",
        "0,1,0",
        "--t-rot-deg",
        "7",
        "--t-rot-axis",
        "0,1,0",
        "--t-trans-mm",
        "12",
        "--t-trans-dir",
        "1,0,0",
        "--tol-mm",
        "0.5",
        "--tol-deg",
        "0.1",
        "--gain",
        "0.9",
    ]
    code, out, _ = run_cli([*args, "--max-iterations", "3", "--json"], capsys)
    res = json.loads(out)
    assert code == 0 and res["stop_reason"] == "max_iterations" and res["iterations"] == 3
    code, out2, _ = run_cli([*args, "--max-iterations", "50", "--json"], capsys)
    res2 = json.loads(out2)
    assert res2["converged"] and res2["final_mm"] < 0.5 and res2["final_deg"] < 0.1


def test_simulate_table(capsys):
    code, out, _ = run_cli(
        ["simulate", "--calibration-error-deg", "10", "--t-trans-mm", "5"], capsys
    )
    assert code == 0 and "converged after" in out and "moves" in out


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["simulate", "--tol-mm", "-0.1"], "--tol-mm: expected a positive number"),
        (["simulate", "--tol-deg", "nan"], "--tol-deg: expected a finite number"),
        (["simulate", "--b0-rot-axis", "0,0,0"], "--b0-rot-axis: expected a non-zero vector"),
        (["simulate", "--t-trans-dir", "1,2"], "--t-trans-dir: expected three numbers"),
        (["simulate", "--max-iterations", "-3"], "--max-iterations: expected a whole number"),
        (["simulate", "--gain", "3"], "--gain: expected a number in (0, 2)"),
        (["reproduce", "--preset", "lab2"], "--preset: expected one of"),
        (["reproduce", "--preset", "lab", "--robot", "ur5"], "--robot: expected one of"),
        (["reproduce", "--preset", "lab", "--tracker", "vicon"], "--tracker: expected one of"),
        (["reproduce", "--preset", "lab", "--drf", "star"], "--drf: expected one of"),
        (["reproduce", "--preset", "lab", "--errors", "bad"], "--errors: expected one of"),
        (["reproduce", "--preset", "lab", "--repetitions", "0"], "--repetitions: expected"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, expect, capsys):
    with pytest.raises(SystemExit) as exc:
        code = main(args)
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    code, _, err = run_cli(["reproduce", "--preset", "experiment", "--out", str(blocker)], capsys)
    assert code == 2 and "--out" in err and "is a file" in err
    code, _, err = run_cli(["reproduce", "--out", str(blocker / "sub")], capsys)
    assert code == 2 and "cannot write" in err and len(err.strip().splitlines()) == 1
    assert blocker.read_text() == "keep me"


def test_console_script_reports_without_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "trackloop.cli", "simulate", "--tol-mm", "0"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--tol-mm" in proc.stderr


@pytest.fixture(scope="module")
def experiment_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["reproduce", "--preset", "experiment", "--out", str(out)]) == 0
    return out


def test_reproduce_experiment_writes_consistent_values(experiment_report):
    out = experiment_report
    summary = json.loads((out / "summary.json").read_text())
    assert summary["preset"] == "experiment" and summary["trials"] == 308
    assert summary["version"] == __version__ and summary["seed"] == 0
    assert summary["config"]["n_theta_deg"] == {"start": 0.0, "stop": 60.0, "step": 10.0}
    df = pd.read_parquet(out / "trials.parquet")
    assert len(df) == 308
    meta = json.loads(pq.read_schema(out / "trials.parquet").metadata[b"trackloop"])
    assert meta["trackloop_version"] == __version__ and meta["preset"] == "experiment"
    for var, v in summary["variations"].items():
        sub = df[df.variation == var]
        # recompute N_MAX from the trial rows, independently of the metrics module
        per_value = {}
        for value, rows in sub.groupby("value"):
            g = rows.sort_values("n_theta_deg")
            ok = g.converged.to_numpy()
            k = len(ok) if ok.all() else int(np.argmin(ok))
            per_value[f"{value:g}"] = float(g.n_theta_deg.iloc[k - 1])
        assert v["nmax_deg_by_value"] == per_value
        assert v["nmax_deg"] == min(per_value.values()) == 50.0  # 60 deg never converges
        at = sub[sub.n_theta_deg == v["nmax_deg"]].iterations
        assert v["iterations_at_nmax"] == {"median": float(at.median()), "max": int(at.max())}
        assert (sub[sub.n_theta_deg == 60.0].stop_reason == "max_iterations").all()
        assert set(v["exp_fit"]) == {"a", "b", "c", "r2"} and v["exp_fit"]["r2"] > 0.9
    # theta variations commute with N: iterations identical, correlation undefined (null)
    assert summary["variations"]["B0_theta"]["pearson"] == {"r": None, "p": None}
    assert "zero variance" in summary["variations"]["B0_theta"]["reasons"]["pearson"]
    assert summary["variations"]["B0_d"]["pearson"]["r"] > 0.9


def test_reproduce_writes_figures_and_report(experiment_report):
    out = experiment_report
    for fig in ("fig3.png", "fig4.png"):
        img = Image.open(out / fig)
        assert img.size[0] >= 800 and img.size[1] >= 500
        assert __version__ in img.info["Software"]
        assert json.loads(img.info["Description"])["seed"] == 0
    text = (out / "report.md").read_text()
    assert "| N_MAX | B0_d | 50° (experiment) | 50° |" in text
    assert "naive arithmetic: general inverse" in text
    assert "Choices the paper leaves open" in text


def test_bench_json(capsys):
    code, out, _ = run_cli(["bench", "--json", "--baseline-trials", "20", "--repeat", "1",
                            "--twin-repetitions", "1", "--twin-baseline-trials", "3",
                            "--lab-repetitions", "1", "--calibration-samples", "2000",
                            "--wire-iterations", "20", "--crc-kb", "0", "--stream-seconds", "0"],
                           capsys)
    res = json.loads(out)
    assert code == 0
    twin = res.pop("twin")
    lab = res.pop("lab")
    kernels = res.pop("kernels")
    assert set(kernels) >= {"backend"} or kernels
    cal = res.pop("calibration")
    wire = res.pop("wire")
    assert wire["iterations"] == 20
    assert 0 < wire["round_trip_median_ms"] <= wire["round_trip_p99_ms"]
    assert 0 < wire["supervisor_median_ms"] < wire["round_trip_median_ms"] * 10
    assert cal["samples"] == 2000 and cal["elapsed_s"] > 0 and cal["peak_rss_mb"] > 0
    assert cal["x_error_mm"] < 0.5 and cal["x_error_deg"] < 0.1
    assert res.pop("reasons") == {}
    assert lab["repetitions"] == 1 and lab["trials"] == 308 and lab["elapsed_s"] > 0
    assert set(res) == {"trials", "engine_s", "baseline_trials", "baseline_s", "speedup"}
    assert twin["baseline_trials"] == 3 and twin["batched_trials"] == 308
    assert twin["speedup"] == pytest.approx(
        twin["batched_iterations_per_s"] / twin["baseline_iterations_per_s"])
    assert res["trials"] == 102_184 and res["baseline_trials"] == 20
    assert res["speedup"] == pytest.approx(
        (res["baseline_s"] / 20) / (res["engine_s"] / res["trials"])
    )


def test_reproduce_keeps_earlier_files_on_failure(tmp_path, monkeypatch, capsys):
    from trackloop.studies import report

    old = '{"preset": "experiment", "version": "old"}'  # an earlier trackloop report
    (tmp_path / "summary.json").write_text(old)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(report, "plot_fig4", boom)
    with pytest.raises(OSError):
        main(["reproduce", "--preset", "experiment", "--no-alternatives", "--out", str(tmp_path)])
    assert (tmp_path / "summary.json").read_text() == old
    assert not [p for p in Path(tmp_path).iterdir() if p.name.startswith(".")]


def test_reproduce_with_a_config_file(tmp_path, capsys):
    cfg = tmp_path / "study.toml"
    cfg.write_text('side = "left"\n[rule]\nmax_iterations = 20\n[t_nominal]\n'
                   "rotvec_deg = [20, 0, 0]\ntranslation_mm = [0, 0, 100]\n")
    out = tmp_path / "out"
    assert main(["reproduce", "--preset", "experiment", "--config", str(cfg), "--out", str(out),
                 "--no-alternatives"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["side"] == "left" and s["config"]["rule"]["max_iterations"] == 20
    assert s["config"]["t_nominal"]["rotvec_deg"] == [20.0, 0.0, 0.0]
    df = pd.read_parquet(out / "trials.parquet")
    assert df.iterations.max() <= 20
    # with 20 moves at most, 50 deg no longer converges from a 100 mm offset (0.845^20 > 0.01)
    assert all(v["nmax_deg"] < 50.0 for v in s["variations"].values())


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ('{"rule": {"tol_mm": -1}}', "rule.tol_mm: expected a positive"),
        ('{"sweeps": 1}', "unknown key 'sweeps'"),
        ('{"n_axis": [0, 0, 0]}', "n_axis: expected a non-zero vector"),
        ('{"n_theta_deg": {"start": 0, "stop": 60}}', "missing 'step'"),
        ('{"side": "up"}', "side: expected 'right' or 'left'"),
        ("{x", "not valid JSON"),
        ('{"n_theta_deg": {"start": 0, "stop": 60, "step": 1e-5}}', "at most 50,000,000"),
    ],
)
def test_bad_config_file(tmp_path, capsys, text, expect):
    f = tmp_path / "c.json"
    f.write_text(text)
    code, _, err = run_cli(["reproduce", "--config", str(f), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and expect in err and len(err.strip().splitlines()) == 1
