"""`fvkv demo` runs end to end and its outputs exist and parse."""

from __future__ import annotations

import csv
import json

from fvkv.cli import build_parser, main


def test_demo_writes_csv_json_png(tmp_path, capsys):
    out = tmp_path / "demo"
    assert (
        main(
            [
                "demo",
                "--frames",
                "60",
                "--mid-capacity",
                "6",
                "--layers",
                "2",
                "--tokens",
                "16",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "constant over 60 frames" in printed and "places with kcenter" in printed
    rows = list(csv.DictReader((out / "demo.csv").open()))
    assert len(rows) == 60
    assert len({r["cache_bytes"] for r in rows}) == 1
    assert int(rows[-1]["unbounded_bytes"]) == 60 * int(rows[0]["unbounded_bytes"])
    assert all(len(r["retained"].split()) <= 7 for r in rows)  # first frame + M = 6
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cache_bytes_constant"] is True and summary["frames"] == 60
    assert summary["places_kcenter"] >= summary["places_fifo"]
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_help_documents_every_option():
    parser = build_parser()
    demo = parser._subparsers._group_actions[0].choices["demo"]
    for action in demo._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"--{action.dest} has no help text"
