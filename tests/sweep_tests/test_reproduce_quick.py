"""The whole paper pipeline in quick mode, made smaller still: 13 figures at the paper's
parameters and 13 at the shifted slopes, and a report whose claims carry numbers and
computed verdicts, with the cost of each sweep."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

from analysis import claims as cl

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("reproduce_paper",
                                                  ROOT / "scripts" / "reproduce_paper.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(tmp_path, *extra):
    figs, report = tmp_path / "figures", tmp_path / "results" / "report.md"
    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), "--quick",
           "--runs", str(tmp_path / "runs"), "--figures", str(figs), "--report", str(report),
           "--workers", "2", "--seeds", "2", "--set", "protocol.settle_steps=2000",
           "--set", "protocol.steps=4000", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=400,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    return res, figs, report


def test_shifted_slopes_are_needed_only_where_a_paper_claim_is_not_reproduced():
    rp = _script()

    def claim(key, verdict):
        return cl.Claim(key, key, "", verdict, "1", "rule")

    every = [claim(k, cl.REPRODUCED) for k, _ in rp.CLAIMS]
    assert rp.needed_groups(every, list(rp.GROUPS)) == {}
    # one claim of the base case (measured on the beta sweep's runs) inconclusive, one of
    # Fig. 10 not reproduced: those two groups need the shifted slopes, the others do not
    mixed = [claim(c.key, cl.INCONCLUSIVE if c.key == "layer_height" else
                   cl.NOT_REPRODUCED if c.key == "polydisperse_faster" else c.verdict)
             for c in every]
    assert rp.needed_groups(mixed, list(rp.GROUPS)) == {
        "beta": ["layer_height"], "polydisperse": ["polydisperse_faster"]}
    # a group left out of the call is never added
    assert rp.needed_groups(mixed, ["beta", "single"]) == {"beta": ["layer_height"]}


def test_reproduce_paper_quick_writes_both_settings_and_the_report(tmp_path):
    res, figs, report = _run(tmp_path, "--shifted", "all")
    assert res.returncode == 0, res.stderr[-3000:]
    for k in range(1, 14):
        for suffix in ("", "_shifted"):
            p = figs / f"fig{k:02d}{suffix}.png"
            assert p.exists() and p.stat().st_size > 10_000, p
    text = report.read_text()
    doc = json.loads(report.with_suffix(".json").read_text())
    keys = {c["key"] for c in doc["claims"]}
    assert len(keys) == 18
    for setting in ("paper", "shifted"):
        rows = [c for c in doc["claims"] if c["setting"] == setting]
        assert {c["key"] for c in rows} == keys
        for c in rows:
            assert c["verdict"] in ("reproduced", "not reproduced", "inconclusive")
            assert any(ch.isdigit() for ch in c["measured"]), c
            assert c["rule"]
    assert "β = 17" in doc["parameters"]["paper"] and "β = 25" in doc["parameters"]["shifted"]
    assert "Quick mode" in text and "±" in text and "## Cost" in text
    # the cost of each sweep: runs computed, steps, core-seconds; β = 20 with rotation and
    # the monodisperse runs at 20 are the beta sweep's runs (linked, not run again)
    cost = {r["sweep"]: r for r in doc["cost"]}
    assert cost["rotation"]["linked"] == 2 and cost["polydisperse"]["linked"] == 2
    assert all(r["steps"] > 0 and r["core_s"] > 0 for r in doc["cost"])
    # and the machine they were measured on, which the cost belongs to
    cpu = doc["cost"][0]["cpu"]
    assert cpu and f"cores, CPU {cpu}" in text
    # a second call reuses every run, and measures the shifted slopes only for the groups
    # with a claim not reproduced at the paper's parameters
    rp = _script()
    again, _, _ = _run(tmp_path, "--only", "beta", "rotation")
    assert again.returncode == 0, again.stderr[-3000:]
    doc = json.loads(report.with_suffix(".json").read_text())
    assert sum(r["computed"] + r["piles"] for r in doc["cost"]) == 0
    text = report.read_text()
    assert "What changed since the previous report" in text
    paper = [cl.Claim(**{k: v for k, v in c.items() if k != "setting"})
             for c in doc["claims"] if c["setting"] == "paper"]
    needed = rp.needed_groups(paper, ["beta", "rotation"])
    shifted = {c["key"] for c in doc["claims"] if c["setting"] == "shifted"}
    assert shifted == {c.key for c in paper if rp.GROUP_OF_CLAIM[c.key] in needed}
    # every pass logged its cost in the run folder; a call that runs nothing reports the
    # logged cost of the sweeps it reads (the first call's computing rows among them)
    log = json.loads((tmp_path / "runs" / rp.COST_LOG).read_text())
    first = {r["sweep"]: r for r in log if r["computed"] > 0}
    assert {"beta", "beta_shifted", "rotation"} <= set(first)
    again, _, _ = _run(tmp_path, "--only", "beta", "--no-run", "--shifted", "all")
    assert again.returncode == 0, again.stderr[-3000:]
    doc = json.loads(report.with_suffix(".json").read_text())
    assert doc["cost_logged"] and "computed at commit" in report.read_text()
    assert "This call ran no sweep (`--no-run`)" in report.read_text()
    rows = [r for r in doc["cost"] if r["computed"] > 0]
    assert {r["sweep"] for r in rows} == {"beta", "beta_shifted"}
    assert {r["sweep"]: r["core_s"] for r in rows} == {
        k: first[k]["core_s"] for k in ("beta", "beta_shifted")}
    assert ("not needed" in text) == (len(needed) < 2)


def test_opening_runs_says_what_it_skipped(tmp_path, capsys):
    from analysis import synthetic as syn

    rp = _script()
    good = syn.write_runs(tmp_path, syn.ensemble(2, n_time=5, t_end=40.0))
    bad = tmp_path / "broken.nc"
    bad.write_bytes(b"not a netCDF file")
    ds = rp.open_completed([str(p) for p in good] + [str(bad)])
    try:
        assert ds.sizes["run"] == 2
    finally:
        ds.close()
    err = capsys.readouterr().err
    assert "opening 3 runs:" in err and "broken.nc" in err


def test_a_small_sweep_is_read_into_memory_and_a_large_one_stays_lazy(tmp_path, monkeypatch):
    from analysis import synthetic as syn

    rp = _script()
    files = [str(p) for p in syn.write_runs(tmp_path, syn.ensemble(2, n_time=5, t_end=40.0))]
    small = rp.open_completed(files)
    try:
        assert small["mean_vx"].chunks is None  # numpy-backed: read once
    finally:
        small.close()
    monkeypatch.setattr(rp, "IN_MEMORY_BYTES", 0)
    large = rp.open_completed(files)
    try:
        assert large["mean_vx"].chunks is not None  # dask-backed, nothing read yet
    finally:
        large.close()
