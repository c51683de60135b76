"""``trackloop bench``: the compiled entries beside the numpy ones, in JSON and as text."""

from __future__ import annotations

import json

import pytest

from trackloop.cli import main

SMALL = [
    "--baseline-trials",
    "3",
    "--repeat",
    "1",
    "--twin-repetitions",
    "1",
    "--twin-baseline-trials",
    "2",
    "--lab-repetitions",
    "0",
    "--calibration-samples",
    "0",
    "--wire-iterations",
    "0",
    "--threads",
    "1",
    "--crc-kb",
    "0",
    "--stream-seconds",
    "0",
]


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_json_holds_the_kernels_and_their_checks(capsys):
    code, out, err = run_cli(["bench", "--json", *SMALL], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res.pop("reasons") == {}
    kern = res["kernels"]
    assert kern["threads"] == [1] and kern["max_threads"] >= 1 and kern["numba"]
    assert set(kern["warm_up"]["groups_s"]) == {"paper", "ik", "tracker", "twin", "crc"}
    assert "crc" not in res and "tracker_stream" not in res  # 0 skips them
    paper = kern["paper_grid"]
    assert paper["threads"]["1"]["ratio"] == pytest.approx(
        res["engine_s"] / paper["threads"]["1"]["s"]
    )
    assert paper["equal"]["stop_equal"] and paper["equal"]["iterations_equal"]
    twin = res["twin"]["compiled"]
    assert twin["equal"]["stop_equal"] and twin["equal"]["moves_equal"]
    assert twin["threads"]["1"]["iterations_per_s"] > 0
    assert "compiling the kernels" in err


def test_text_names_numpy_and_compiled_side_by_side(capsys):
    code, out, _ = run_cli(["bench", *SMALL], capsys)
    assert code == 0
    for line in (
        "paper grid (numpy): 102,184 trials",
        "paper grid (compiled, 1 thread):",
        "paper grid, compiled = numpy: yes",
        "twin (numpy oracle), batched:",
        "twin (compiled, 1 thread):",
        "twin, compiled = numpy: yes (stop, iterations, moves equal trial by trial",
    ):
        assert line in out, line


def test_no_compiled_leaves_the_kernels_out(capsys):
    code, out, _ = run_cli(["bench", "--json", "--no-compiled", *SMALL], capsys)
    res = json.loads(out)
    assert code == 0 and "kernels" not in res and res["twin"]["compiled"] is None


@pytest.mark.parametrize("bad", ["0", "1,x", "", "-1"])
def test_bad_thread_lists_are_refused_naming_the_option(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--threads", bad])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--threads" in err


def test_bench_times_a_monte_carlo_study_in_its_own_process(capsys):
    code = main(
        [
            "bench",
            "--json",
            "--baseline-trials",
            "5",
            "--repeat",
            "1",
            "--twin-repetitions",
            "1",
            "--twin-baseline-trials",
            "0",
            "--lab-repetitions",
            "0",
            "--calibration-samples",
            "0",
            "--wire-iterations",
            "0",
            "--no-compiled",
            "--study-trials",
            "1000",
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    s = out["study"]
    assert s["trials"] >= 1000 and s["workers"] == 1
    assert s["elapsed_s"] > 0 and s["trials_per_s"] > 0 and s["peak_rss_mb"] > 50


def small_link(crc_kb: str, seconds: str) -> list[str]:
    """SMALL with the CRC and tracker-stream entries on, at the given sizes."""
    return [*SMALL[:-4], "--crc-kb", crc_kb, "--stream-seconds", seconds]


def test_crc_and_tracker_stream_entries_in_json_and_text(capsys):
    code, out, err = run_cli(["bench", "--json", *small_link("16", "1")], capsys)
    assert code == 0, err
    res = json.loads(out)
    crc = res["crc"]
    assert crc["bytes"] == 16 * 1024 and crc["equal"] is True
    assert crc["python_mb_s"] > 0 and crc["compiled_mb_s"] > 0
    assert crc["ratio"] == pytest.approx(crc["compiled_mb_s"] / crc["python_mb_s"])
    link = res["tracker_stream"]
    assert link["tool_planned"] == 200 and link["images_sent"] == 30 and link["crc"] == "compiled"
    assert link["tool_received"] == link["tool_sent"] == 200 and link["in_order"]
    assert 0 < link["median_gap_ms"] <= link["longest_gap_ms"]
    assert link["stopped"] is None and link["stream_mb_s"] > 0
    assert "CRC-64 on 16 KiB" in err and "tracker link" in err
    code, out, _ = run_cli(["bench", *small_link("16", "1")], capsys)
    assert code == 0
    assert "  CRC-64 on 16 KiB: compiled " in out and "MB/s, pure Python " in out
    assert "same value: yes" in out
    line = next(ln for ln in out.splitlines() if "tracker link" in ln)
    assert "640x480 8-bit IMAGE at 30 fps + tool at 200 Hz" in line and "compiled CRC" in line
    assert "200 of 200 tool frames, longest gap " in line and "stopped" not in line


def test_no_compiled_times_the_pure_crc_alone(capsys):
    code, out, _ = run_cli(["bench", "--no-compiled", *small_link("8", "0")], capsys)
    assert code == 0 and "CRC-64 on 8 KiB: compiled left out, pure Python" in out
    assert "tracker link" not in out


@pytest.mark.parametrize(("option", "value"), [("--crc-kb", "65537"), ("--stream-seconds", "61")])
def test_crc_and_stream_sizes_are_capped(option, value, capsys):
    assert main(["bench", option, value]) == 2
    assert f"{option} {value}:" in capsys.readouterr().err


def test_hazards_reports_every_hostile_scenario_and_the_campaign(capsys):
    code, out, err = run_cli(
        ["bench", "--json", *SMALL, "--no-compiled", "--hazards", "20"], capsys
    )
    assert code == 0, err
    h = json.loads(out)["hazards"]
    for row in h["frozen_tracker"].values():
        assert row["stops"] == {"tracking_frozen": row["runs"]}
        assert row["moves_after_freeze_max"] <= 1 and row["walk_after_freeze_mm_max"] <= 5.0
    for key in ("target_100_mm_away", "target_900_mm_away"):
        assert all(r == {"exit_code": 5, "commands_sent": 0} for r in h[key].values())
    assert h["refine_at_120_deg"]["reached"] == h["refine_at_120_deg"]["runs"]
    assert h["absurd_settings"]["refused"] == h["absurd_settings"]["tried"] == 5
    assert h["campaign"]["sequences"] == 20 and h["campaign"]["commands_checked"] > 0
    from trackloop.cli.bench import _print_hazards

    _print_hazards(h)  # the text the command prints from the same figures
    out = capsys.readouterr().out
    assert "hazards, fault campaign: 20 sequences" in out
    assert "hazards, frozen tracker (refine, 10 runs): tracking_frozen 10" in out
