"""The jaxrace command: help, tracks subcommands, race, and one-line errors for user mistakes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from jaxrace.cli import main


def test_help_lists_the_subcommands():
    proc = subprocess.run([sys.executable, "-m", "jaxrace.cli", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0
    for word in ("tracks", "race", "generate", "inspect"):
        assert word in proc.stdout


def test_user_mistakes_print_one_line_and_exit_2():
    proc = subprocess.run([sys.executable, "-m", "jaxrace.cli", "tracks", "show", "daytona", "--out", "x.png"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith("jaxrace: error: unknown track 'daytona'")
    assert "Traceback" not in proc.stderr


def test_a_bad_device_count_stops_generate_before_it_writes(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JAXRACE_CPU_DEVICES", "two")
    assert main(["generate", "--hours", "0.01", "--out", str(tmp_path / "d"), "--quiet"]) == 2
    assert capsys.readouterr().err.startswith("jaxrace: error: JAXRACE_CPU_DEVICES must be a whole number")
    assert not (tmp_path / "d").exists()


def test_tracks_list_json(capsys):
    assert main(["tracks", "list", "--json", "--procedural", "1"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["name"] == "lvms" and 2440 < rows[0]["length_m"] < 2480
    assert 25 < rows[0]["lap_time_s"] < 35
    assert rows[1]["name"] == "procedural:0"


def test_tracks_show_writes_a_png(tmp_path, capsys):
    out = tmp_path / "lvms.png"
    assert main(["tracks", "show", "lvms", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "wrote" in capsys.readouterr().out
    assert main(["tracks", "show", "lvms", "--out", str(tmp_path / "x.jpg")]) == 2


def test_tracks_export_round_trips(tmp_path):
    from jaxrace.track import builtin_track, load_tumftm_csv

    assert main(["tracks", "export", "lvms", "--out", str(tmp_path)]) == 0
    back = load_tumftm_csv(tmp_path / "lvms.csv")
    assert abs(float(back.length) - float(builtin_track("lvms").length)) < 0.5
    header = (tmp_path / "racelines" / "lvms.csv").read_text().splitlines()[0]
    assert header.startswith("# x_m,y_m")


def test_race_json_has_the_documented_fields(capsys):
    assert main(["race", "--track", "lvms", "--cars", "3", "--laps", "1", "--races", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("races", "cars", "laps", "mean_lap_s", "overtakes_per_car_per_10_laps",
                "contacts_caused_per_car_hour", "drafts", "defends", "yields", "off_track_s", "non_finite"):
        assert key in out, key
    assert out["races"] == 2 and out["cars"] == 3 and out["non_finite"] == 0


@pytest.mark.parametrize("argv, message", [
    (["race", "--races", "0"], "--races must be at least 1"),
    (["race", "--cars", "0"], "--cars must be between 1 and 32"),
    (["race", "--track", "nowhere.csv"], "no such track file"),
])
def test_race_rejects_bad_arguments(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err
