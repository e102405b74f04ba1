"""The paper's tables: layout of Tables I and III, the ablation grid, config errors."""

from __future__ import annotations

import math

import pytest

from jaxrace.errors import JaxraceError
from jaxrace.eval import tables as TB


def _row(scene, model, rmse1, nll1=float("nan")):
    return {"scene": scene, "model": model, "rmse_1s": rmse1, "rmse_1.5s": 2 * rmse1, "nll_1s": nll1,
            "nll_1.5s": nll1 + 1, "samples": 100 if scene == "solo" else 40}


def test_table1_layout_matches_the_original():
    rows = [_row(s, m, r, n) for s in ("solo", "four_player")
            for m, r, n in (("tpp", 1.2, 2.1), ("bc", 1.9, float("nan")), ("mtp", 1.4, 3.4))]
    md = TB.table1_markdown(rows).splitlines()
    assert md[0] == "| metric | horizon (s) | scene | bc | mtp | tpp |"  # the original's column order
    assert md[2] == "| RMSE (m) | 1 | solo | 1.90 | 1.40 | 1.20 |"
    assert "| RMSE (m) | 1.5 | four_player | 3.80 | 2.80 | 2.40 |" in md
    assert "| NLL (nats/pt) | 1 | solo | - | 3.40 | 2.10 |" in md  # BC has no density
    assert md[-1] == "validation samples: solo 100, four_player 40"
    assert sum(ln.startswith("| ") for ln in md) == 1 + 2 * 2 * 2


def test_ablation_grid_and_table3_layout():
    variants = TB.ablation_variants()
    assert len(variants) == 6 and len({v[0] for v in variants}) == 6
    assert {(dt, rl) for _, dt, rl in variants} == {(dt, rl) for dt in (0.01, 0.02, 0.05) for rl in (True, False)}
    rows = [{"variant": n, "past_interval_s": dt, "raceline_input": rl, "rmse_0.5s": dt * 100 + rl,
             "rmse_1s": 10 + dt * 100} for n, dt, rl in variants]
    md = TB.table3_markdown(rows).splitlines()
    assert md[0] == "| metric | horizon (s) | race line input | 0.01 s | 0.02 s | 0.05 s |"
    assert md[2] == "| RMSE (m) | 0.5 | no | 1.00 | 2.00 | 5.00 |"
    assert md[3] == "| RMSE (m) | 0.5 | yes | 2.00 | 3.00 | 6.00 |"
    assert md[5] == "| RMSE (m) | 1 | yes | 11.00 | 12.00 | 15.00 |"
    missing = TB.table3_markdown(rows[:1]).splitlines()
    assert missing[2].endswith("| - | - | - |") and not math.isnan(rows[0]["rmse_0.5s"])


@pytest.mark.parametrize("kwargs, match", [
    ({"preset": "huge"}, "preset must be one of"),
    ({"hours": 0}, "hours must be a positive number"),
    ({"tables": (4,)}, "tables must be a non-empty subset"),
    ({"tpp_steps": -1}, "tpp_steps must be an integer >= 0"),
    ({"rcp_laps": 0}, "rcp_laps must be a positive integer"),
])
def test_config_errors(kwargs, match):
    with pytest.raises(JaxraceError, match=match):
        TB.TablesConfig(**kwargs)


def test_make_tables_refuses_a_bad_dataset(tmp_path):
    (tmp_path / "notdata").mkdir()
    with pytest.raises(JaxraceError, match="manifest"):
        TB.make_tables(str(tmp_path / "work"), TB.TablesConfig(tables=(1,)), data_dir=str(tmp_path / "notdata"),
                       progress=False, log=lambda *a: None)
    assert not (tmp_path / "work" / "tables.json").exists()  # nothing half-written
