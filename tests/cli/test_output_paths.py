"""Output names: the empty string, the current folder, and a help text that states the check
it documents."""

from __future__ import annotations

import re
from typing import Any, cast

import pytest

from trackloop.cli import build_parser, main
from trackloop.cli import compare as compare_cli
from trackloop.errors import InputError
from trackloop.studies import compare


def call(args: list[str]) -> int:
    """``main(args)``, with argparse's exit (a bad option's type) as its code."""
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.mark.parametrize(
    "command",
    [
        ["calibrate", "pairs.csv"],
        ["simulate-calibration"],
        ["reproduce", "--preset", "experiment"],
        ["compare", "--quick"],
    ],
)
def test_an_empty_out_is_named_as_such(command, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pairs.csv").write_text("")
    assert call([*command, "--out", ""]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        f"trackloop {command[0]}: error: argument --out: expected a file (or folder) name, got "
        "an empty string"
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pairs.csv"]


def test_the_current_folder_is_refused_as_a_report_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # empty: it used to pass the check and fail after the study
    assert main(["reproduce", "--preset", "experiment", "--out", "."]) == 2
    assert capsys.readouterr().err.strip() == (
        "trackloop reproduce: error: --out: . is the current folder; the report replaces its "
        "folder as a whole: name a new folder (e.g. --out ./report)"
    )
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    assert main(["compare", "--quick", "--out", ".."]) == 2
    assert "--out: .. is the current folder or holds it" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["sub"]


def test_compare_help_states_the_max_error_deg_check():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    p = cast(dict[str, Any], sub.choices)["compare"]
    action = next(a for a in p._actions if "--max-error-deg" in a.option_strings)
    m = re.search(r"at most (\d+(?:\.\d+)?)", action.help or "")
    assert m, action.help
    cap = float(m.group(1))
    assert cap == compare_cli.MAX_ERROR_DEG == compare.MAX_ERROR_DEG
    assert compare.CompareConfig(max_error_deg=cap).max_error_deg == cap  # the cap is taken
    with pytest.raises(InputError, match=f"expected at most {cap:g} degrees"):
        compare.CompareConfig(max_error_deg=cap + 0.5)
