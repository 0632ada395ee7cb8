"""The whole paper pipeline in quick mode, made smaller still: 13 figures and a report whose
rows carry numbers and computed verdicts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_reproduce_paper_quick_writes_13_figures_and_the_report(tmp_path):
    figs, report = tmp_path / "figures", tmp_path / "results" / "report.md"
    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), "--quick",
           "--runs", str(tmp_path / "runs"), "--figures", str(figs), "--report", str(report),
           "--workers", "2", "--seeds", "2", "--set", "protocol.settle_steps=2000",
           "--set", "protocol.steps=4000"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "MPLBACKEND": "Agg"})
    assert res.returncode == 0, res.stderr[-3000:]
    for k in range(1, 14):
        p = figs / f"fig{k:02d}.png"
        assert p.exists() and p.stat().st_size > 10_000, p
    text = report.read_text()
    rows = json.loads(report.with_suffix(".json").read_text())
    claims = " ".join(r["claim"] for r in rows)
    for needle in ("all but the smallest", "faster for larger", "saturates", "√x",
                   "Without rotation segregation", "flow is (substantially) faster",
                   "Fig. 9", "Polydisperse", "single large grain", "near zero at the base",
                   "Angular velocity", "30 high"):
        assert needle in claims, needle
    for r in rows:
        assert r["verdict"] in ("reproduced", "not reproduced", "inconclusive")
        assert any(ch.isdigit() for ch in r["numbers"]), r
    assert "±" in text and "Quick mode" in text and "## Conventions" in text
    # a second call reuses every run
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                           env={**__import__("os").environ, "MPLBACKEND": "Agg"})
    assert again.returncode == 0, again.stderr[-3000:]
    assert "'completed': 0," in report.read_text() and "failed: 0" in report.read_text()
