"""Opening and analysing many runs: time and peak memory for 1000 (or 10,000) base-size runs.

Each run has the base scene's size (2020 grains, 201 records, 40 layers) and no per-grain
series, as a parameter study stores them. `--templates` distinct runs are written through
the project's writer (`datasets.writer.RunWriter`, via `analysis.synthetic`, in parallel
processes: about 2-4 s a run here, so writing 1000 would take most of an hour); the rest
are copies of them, each given its own run_id and seed (attributes rewritten with netCDF4),
so that every file is a distinct run of one scene. Then, each in a fresh process:

- cold: `analysis.open_runs` with an empty run index (every file read), then the layer-
  averaged velocity profile over the second half of the records, computed;
- warm: the same again, the run index now filled (as for any later analysis of the runs);
- with ``--baseline-commit C``: the same with the reader of commit C (run from a
  ``git archive`` of it), for the before/after ratio measured on the same files.

Peak RSS is the process's (``ru_maxrss``), imports included.

Usage::

    python scripts/bench_analysis_scale.py                       # 1000 runs, temporary folder
    python scripts/bench_analysis_scale.py --runs 10000 --dir /tmp/scale --keep
    python scripts/bench_analysis_scale.py --runs 1000 --baseline-commit 5f182a4
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import os
import pathlib
import resource
import shutil
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parent.parent
MB = 1e6


def _write_template(job) -> str:
    i, directory = job
    from analysis import synthetic

    run = synthetic.SyntheticRun(n_small=2000, n_large=20, n_time=201, t_end=200.0,
                                 n_layer=40, seed=i, noise=0.02, grain_fields=())
    return str(run.write(pathlib.Path(directory) / f"run-{i:05d}.nc"))


def _copy_as(job) -> str:
    """A copy of a template file as another run of the same scene (own id and seed)."""
    src, dst, seed = job
    import netCDF4

    shutil.copyfile(src, dst)
    with netCDF4.Dataset(dst, "a") as nc:
        scene = json.loads(nc.getncattr("scene_json"))
        scene["seed"] = seed
        nc.setncattr("scene_json", json.dumps(scene, sort_keys=True))
        nc.setncattr("seed", seed)
        nc.setncattr("run_id", f"copy-{seed:05d}")
    return dst


def make_runs(directory: pathlib.Path, n: int, n_templates: int, workers: int) -> list[str]:
    directory.mkdir(parents=True, exist_ok=True)
    existing = sorted(str(p) for p in directory.glob("run-*.nc"))
    if len(existing) == n:
        return existing  # reuse (--dir ... --keep)
    for p in existing:
        os.unlink(p)
    ctx = multiprocessing.get_context("spawn")
    n_templates = min(n_templates, n)
    with cf.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        templates = sorted(pool.map(_write_template, [(i, str(directory))
                                                      for i in range(n_templates)]))
        jobs = [(templates[i % n_templates], str(directory / f"run-{i:05d}.nc"), i)
                for i in range(n_templates, n)]
        copies = list(pool.map(_copy_as, jobs, chunksize=64))
    return sorted(templates + copies)


MEASURE = r"""
import json, resource, sys, time
t0 = time.perf_counter()
import analysis
t_import = time.perf_counter() - t0
paths = json.load(open(sys.argv[1]))
t0 = time.perf_counter()
ds = analysis.open_runs(paths)
t_open = time.perf_counter() - t0
t_min = float(ds["time"][ds.sizes["time"] // 2])
t0 = time.perf_counter()
prof = analysis.velocity_profile(ds, t_min=t_min).compute()
t_prof = time.perf_counter() - t0
assert int(prof["n"].max()) == len(paths), prof["n"].max()
ds.close()
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6
print(json.dumps({"t_import": t_import, "t_open": t_open, "t_prof": t_prof, "rss": rss,
                  "n_runs": int(ds.sizes["run"])}))
"""


def measure(paths_file: pathlib.Path, index_dir: pathlib.Path | None, source: pathlib.Path
            ) -> dict:
    env = dict(os.environ, PYTHONPATH=str(source), MPLBACKEND="Agg")
    if index_dir is not None:
        env["CHUTE_RUN_INDEX"] = str(index_dir)
    proc = subprocess.run([sys.executable, "-c", MEASURE, str(paths_file)], env=env,
                          capture_output=True, text=True, cwd=source)
    if proc.returncode != 0:
        raise RuntimeError(f"measurement failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def baseline_tree(commit: str, into: pathlib.Path) -> pathlib.Path:
    """The source tree of `commit` (git archive), to run its reader."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--templates", type=int, default=50,
                   help="distinct runs written through the writer (default 50)")
    p.add_argument("--dir", type=pathlib.Path, default=None,
                   help="where to write the runs (default: a temporary folder, removed)")
    p.add_argument("--keep", action="store_true", help="keep the files in --dir")
    p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)))
    p.add_argument("--baseline-commit", default=None,
                   help="also measure the reader of this commit on the same files")
    args = p.parse_args(argv)

    root = args.dir or pathlib.Path(tempfile.mkdtemp(prefix="bench-scale-"))
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="bench-scale-work-"))
    try:
        t0 = time.perf_counter()
        paths = make_runs(root / "runs", args.runs, args.templates, args.workers)
        t_write = time.perf_counter() - t0
        disk = sum(os.path.getsize(f) for f in paths) / MB
        paths_file = scratch / "paths.json"
        paths_file.write_text(json.dumps(paths))
        index_dir = scratch / "index"
        rows = [("cold (empty run index)", measure(paths_file, index_dir, REPO)),
                ("warm (run index filled)", measure(paths_file, index_dir, REPO))]
        if args.baseline_commit:
            tree = baseline_tree(args.baseline_commit, scratch / "baseline")
            rows.append((f"reader of {args.baseline_commit}", measure(paths_file, None, tree)))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        if args.dir is None or not args.keep:
            shutil.rmtree(root, ignore_errors=True)

    print(f"\n{args.runs} runs x 2020 grains x 201 records x 40 layers, no per-grain series: "
          f"{disk:.0f} MB on disk ({min(args.templates, args.runs)} written through the "
          f"writer, the rest copies with their own run_id and seed; {t_write:.0f} s)\n")
    header = ["", "open_runs s", "profile s", "open + profile s", "peak RSS MB", "import s"]
    lines = [[name, f"{r['t_open']:.2f}", f"{r['t_prof']:.2f}",
              f"{r['t_open'] + r['t_prof']:.2f}", f"{r['rss']:.0f}", f"{r['t_import']:.2f}"]
             for name, r in rows]
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    fmt = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                  for i, (c, w) in enumerate(zip(cells, widths)))
    print(fmt(header))
    print(fmt(["-" * w for w in widths]))
    for line in lines:
        print(fmt(line))
    if args.baseline_commit:
        new, old = rows[0][1], rows[-1][1]
        ratio = (new["t_open"] + new["t_prof"]) / (old["t_open"] + old["t_prof"])
        print(f"\ncold open + profile against the reader of {args.baseline_commit}: "
              f"{ratio:.3f}x the time, {new['rss'] / old['rss']:.2f}x the peak RSS")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
