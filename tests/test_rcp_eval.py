"""The closed-loop lap harness of the RCP table: trivial controllers, output."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxrace import cli
from jaxrace.control.laps import LapConfig
from jaxrace.errors import JaxraceError
from jaxrace.eval import rcp_eval as E
from jaxrace.policies.rcp import make_reference
from jaxrace.race.rollout import constant_driver
from jaxrace.race.tracks import race_track


@pytest.fixture(scope="module")
def track():
    return race_track("lvms")


@pytest.fixture(scope="module")
def laps(track):
    ref = make_reference(track, "raceline")
    cfg = LapConfig(num_laps=2, start_ey_m=0.2, seed=3)
    fwd_driver, _ = E.controller_driver(track, None, "raceline")
    return ref, cfg, E.run_laps(track, fwd_driver, ref, cfg), E.run_laps(track, constant_driver(0.0, 0.0), ref, cfg)


def test_forward_controller_laps(track, laps):
    ref, cfg, fwd, _ = laps
    assert np.all(fwd.finished)
    ref_lap = float(np.sum(float(track.ds) / np.asarray(ref.v)))
    # The forward controller targets 97 % of the profile: slower than the reference lap, well inside the horizon.
    assert np.all(fwd.lap_time > ref_lap) and np.all(fwd.lap_time < 1.1 * ref_lap)
    assert np.all(fwd.tracking_error > 0) and np.all(fwd.tracking_error < 1.0)
    row = E.summarize(fwd)
    assert row["laps"] == 2 and row["laps_run"] == 2
    np.testing.assert_allclose(row["lap_time_s"], float(np.mean(fwd.lap_time)), atol=1e-3)


def test_trivial_controller_never_finishes(laps):
    """Zero steer and zero accel on an oval: the car hits the wall and coasts; no lap, no averages."""
    _, _, _, const = laps
    assert not np.any(const.finished)
    assert np.all(np.isnan(const.lap_time))
    row = E.summarize(const)
    assert row["laps"] == 0 and np.isnan(row["lap_time_s"]) and np.isnan(row["tracking_error_m"])


def test_table_output(tmp_path):
    rows = [{"controller": "forward", "track": "lvms", "reference": "raceline", "tracking_error_m": 0.3,
             "lap_time_s": 30.0, "laps": 8, "laps_run": 8},
            {"controller": "rcp", "track": "lvms", "reference": "raceline", "tracking_error_m": 0.15,
             "lap_time_s": 29.7, "laps": 8, "laps_run": 8}]
    rows = E.with_changes(rows)
    assert rows[1]["tracking_error_change_pct"] == -50.0 and rows[1]["lap_time_change_pct"] == -1.0
    js, md = E.save_table(rows, str(tmp_path))
    assert json.load(open(js)) == rows
    text = open(md).read()
    assert text.startswith("| controller |") and "| rcp | lvms | raceline | 0.150 | 29.700 | 8/8 | -50.0 % | -1.00 % |" in text
    with pytest.raises(JaxraceError, match="num_laps"):
        LapConfig(num_laps=0)
    with pytest.raises(JaxraceError, match="references"):
        E.TableConfig(references=("pitlane",))


def test_cli_rejects_a_missing_checkpoint(tmp_path, capsys):
    code = cli.main(["evaluate", "rcp", "--checkpoint", str(tmp_path / "nope"), "--work", str(tmp_path)])
    assert code == 2
    assert "not a policy folder" in capsys.readouterr().err
    assert cli.main(["evaluate"]) == 2  # a sub-command is required: one line, as every other mistake
    assert "the following arguments are required: TABLE" in capsys.readouterr().err
