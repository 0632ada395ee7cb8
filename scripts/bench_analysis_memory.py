"""Memory of a 100-run profile analysis: per-grain arrays must not be loaded.

Writes N runs the size of the base scene (2020 grains, 200 records, 100 layers, every
per-grain field x, y, vx, vy, omega) through `datasets.writer.RunWriter`
(`analysis.synthetic`), plus the same N runs WITHOUT per-grain fields as a control. Each set
is then measured in a fresh process: open with `analysis.open_runs`, compute the
layer-averaged velocity profile with errors over runs, report the growth of peak RSS
(`resource.getrusage`) and the traced allocation peak (`tracemalloc`), after a one-file
warm-up so that first-use library costs are not counted (the open is timed before
tracemalloc starts; tracing slows Python several-fold). If the per-grain arrays were read,
the first column would exceed the second by about their size; a last row loads ``x`` of every
run to show what reading them costs.

Usage::

    python scripts/bench_analysis_memory.py              # 100 runs in a temporary folder
    python scripts/bench_analysis_memory.py --runs 20 --dir /tmp/bench --keep
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import pathlib
import resource
import shutil
import tempfile
import time
import tracemalloc

MB = 1e6
GRAIN_FIELDS = ("x", "y", "vx", "vy", "omega")


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return peak * 1024 / MB if os.uname().sysname != "Darwin" else peak / MB


def _write_one(job) -> str:
    i, directory, n_time, n_layer, fields = job
    from analysis import synthetic

    run = synthetic.SyntheticRun(n_small=2000, n_large=20, n_time=n_time, t_end=2.0 * n_time,
                                 n_layer=n_layer, seed=i, noise=0.02, grain_fields=fields)
    return str(run.write(pathlib.Path(directory) / f"run-{i:03d}.nc"))


def _write_set(directory: pathlib.Path, n: int, n_time: int, n_layer: int, fields,
               pool) -> list[str]:
    directory.mkdir(parents=True, exist_ok=True)
    existing = sorted(str(p) for p in directory.glob("run-*.nc"))
    if len(existing) == n:
        return existing  # reuse (--dir ... --keep)
    for p in existing:
        os.unlink(p)
    return sorted(pool.map(_write_one, [(i, str(directory), n_time, n_layer, fields)
                                        for i in range(n)]))


def _measure(paths: list[str], control: bool) -> dict:
    """In a fresh process: open, compute a profile, report memory (MB) and times (s)."""
    import analysis

    warm = analysis.open_runs(paths[:1])
    analysis.velocity_profile(warm).compute()
    warm.close()
    out = {"base_rss": _peak_rss_mb()}
    t0 = time.perf_counter()
    ds = analysis.open_runs(paths)
    out["t_open"] = time.perf_counter() - t0
    out["rss_open"] = _peak_rss_mb()
    # tracemalloc slows Python several-fold: on only after the timed open.
    tracemalloc.start()
    fields = [v for v in GRAIN_FIELDS if v in ds]
    out["grain_mb"] = sum(ds[v].nbytes for v in fields) / MB
    out["layer_mb"] = sum(ds[v].nbytes for v in ("vx_layer", "count_layer", "profile_steps")
                          ) / MB
    t0 = time.perf_counter()
    prof = analysis.velocity_profile(ds, t_min=0.25 * float(ds.time[-1])).compute()
    out["t_prof"] = time.perf_counter() - t0  # includes tracemalloc's overhead
    out["traced_prof"] = tracemalloc.get_traced_memory()[1] / MB
    out["rss_prof"] = _peak_rss_mb()
    out["error_method"] = prof.attrs["error_method"]
    if control and "x" in ds:
        tracemalloc.reset_peak()
        x = ds["x"].compute()
        out["x_mb"] = x.nbytes / MB
        out["traced_x"] = tracemalloc.get_traced_memory()[1] / MB
        out["rss_x"] = _peak_rss_mb()
        del x
    tracemalloc.stop()
    ds.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--records", type=int, default=200)
    p.add_argument("--layers", type=int, default=100)
    p.add_argument("--dir", type=pathlib.Path, default=None,
                   help="where to write the runs (default: a temporary folder, removed)")
    p.add_argument("--keep", action="store_true", help="keep the files in --dir")
    p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)))
    args = p.parse_args(argv)

    root = args.dir or pathlib.Path(tempfile.mkdtemp(prefix="bench-analysis-"))
    ctx = multiprocessing.get_context("spawn")  # measurements start from a clean process
    try:
        t0 = time.perf_counter()
        with cf.ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
            with_grain = _write_set(root / "grain", args.runs, args.records, args.layers,
                                    GRAIN_FIELDS, pool)
            without = _write_set(root / "nograin", args.runs, args.records, args.layers, (),
                                 pool)
        t_write = time.perf_counter() - t0
        disk = {k: sum(os.path.getsize(f) for f in v) / MB
                for k, v in (("grain", with_grain), ("nograin", without))}
        res = {}
        for key, paths in (("grain", with_grain), ("nograin", without)):
            with cf.ProcessPoolExecutor(1, mp_context=ctx) as one:
                res[key] = one.submit(_measure, paths, key == "grain").result()
    finally:
        if args.dir is None or not args.keep:
            shutil.rmtree(root, ignore_errors=True)

    g, n = res["grain"], res["nograin"]
    rows = [
        ("per-grain arrays in the files", g["grain_mb"], n["grain_mb"]),
        ("layer arrays a profile reads", g["layer_mb"], n["layer_mb"]),
        ("files on disk", disk["grain"], disk["nograin"]),
        ("peak RSS after warm-up (baseline)", g["base_rss"], n["base_rss"]),
        ("peak RSS growth: open_runs", g["rss_open"] - g["base_rss"],
         n["rss_open"] - n["base_rss"]),
        ("peak RSS growth: open + profile", g["rss_prof"] - g["base_rss"],
         n["rss_prof"] - n["base_rss"]),
        ("  per run file", (g["rss_prof"] - g["base_rss"]) / args.runs,
         (n["rss_prof"] - n["base_rss"]) / args.runs),
        ("traced allocation peak: profile", g["traced_prof"], n["traced_prof"]),
    ]
    print(f"\n{args.runs} runs x 2020 grains x {args.records} records x {args.layers} layers "
          f"(writing both sets: {t_write:.0f} s)")
    print(f"open_runs: {g['t_open']:.2f} s with grain fields, {n['t_open']:.2f} s without "
          f"({10 * g['t_open'] / args.runs:.2f} / {10 * n['t_open'] / args.runs:.2f} s per 10 "
          f"files); profile compute (under tracemalloc) {g['t_prof']:.2f} / {n['t_prof']:.2f} s\n")
    w = max(len(r[0]) for r in rows)
    print(f"{'MB':<{w}}  {'with grain':>11}  {'no grain':>9}  {'difference':>10}")
    print(f"{'-' * w}  {'-' * 11}  {'-' * 9}  {'-' * 10}")
    for name, a, b in rows:
        print(f"{name:<{w}}  {a:11.1f}  {b:9.1f}  {a - b:10.1f}")
    if "x_mb" in g:
        print(f"{'control: peak RSS growth loading x':<{w}}  "
              f"{g['rss_x'] - g['rss_prof']:11.1f}  (x alone is {g['x_mb']:.1f} MB; traced "
              f"peak {g['traced_x']:.1f} MB)")
    extra = (g["rss_prof"] - g["base_rss"]) - (n["rss_prof"] - n["base_rss"])
    share = extra / g["grain_mb"]
    print(f"\nextra RSS due to per-grain arrays / their size = {share:.3f} -> "
          f"{'per-grain arrays are not loaded' if share < 0.1 else 'CHECK: grain data read?'}"
          f"; error method: {g['error_method']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
