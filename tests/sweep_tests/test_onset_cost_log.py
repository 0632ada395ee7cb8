"""The onset study keeps the cost of every stage that computed runs beside the runs, so a
later call that only reads them (`--no-run`) still reports what they cost."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _script():
    sys.path.insert(0, str(ROOT / "scripts"))
    spec = importlib.util.spec_from_file_location("onset_study", ROOT / "scripts" / "onset_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(stage, core):
    return {"stage": stage, "wall_s": core / 2, "workers": 2, "computed": 3, "piles": 1,
            "core_s": core, "steps": 1000, "failed": [], "date": "2026-12-21 10:00"}


def test_stages_of_several_calls_are_logged_in_order(tmp_path):
    os_ = _script()
    assert os_.logged_cost(tmp_path) == []  # no log yet: nothing recorded
    os_.log_cost(tmp_path, _row("onset: first round", 10.0))
    os_.log_cost(tmp_path, _row("onset: round 2 (3 additions)", 4.0))  # a later call
    rows = os_.logged_cost(tmp_path)
    assert [r["stage"] for r in rows] == ["onset: first round", "onset: round 2 (3 additions)"]
    assert [r["core_s"] for r in rows] == [10.0, 4.0]


def test_an_unreadable_log_is_started_afresh(tmp_path):
    os_ = _script()
    (tmp_path / os_.COST_LOG).write_text("{not json")
    assert os_.logged_cost(tmp_path) == []
    os_.log_cost(tmp_path, _row("onset: first round", 1.0))
    assert len(os_.logged_cost(tmp_path)) == 1
