"""The sweep driver: plan the runs, skip the finished ones, send the rest to Dask, grow the table.

    DIR/sweep.json          the validated sweep and its planned runs (run_id, factors)
    DIR/results.parquet     one row per run (results.csv the same), rewritten atomically after each row
    DIR/units.json          the units of the LabResult columns
    DIR/runs/<run_id>/      each run's directory (summary.json, history.csv, crack_events.csv, run.h5, ...,
                            row.json once its task is done, attempt.json)
    DIR/stats.csv, stats.md, strength_vs_element_size.png, histograms.png   (seed statistics)
"""
from __future__ import annotations

import math
import os
import sys
import time

from ..errors import ConfigError
from . import cluster as clustermod
from . import spec as specmod
from .table import CSV, PARQUET, ResultsTable
from .tasks import error_row, run_task

RUNS_DIR = "runs"
PLAN_FILE = "sweep.json"
#: runs per task when sweep.batch = "auto" on a GPU cluster (small specimens only)
AUTO_BATCH_GPU = 8


def plan_tasks(runs, batch, gpu: bool, max_triangles: int, workers: int | None = None) -> list[list]:
    """Group the runs into tasks: K runs per task that share one solver (warpfdem.lab.run_batch), 1 on the CPU.

    batch: an integer K, or "auto": on a GPU cluster the specimens of at most max_triangles
    estimated triangles go K = AUTO_BATCH_GPU to a task, fewer where that would leave some of
    `workers` GPU workers idle; 1 otherwise (the CPU: one run per core)."""
    from ..lab.run import SHARED_SOLVER_KEYS

    small = sum(1 for r in runs if r.triangles_estimate <= max_triangles)
    auto_k = min(AUTO_BATCH_GPU, max(1, math.ceil(small / workers))) if workers else AUTO_BATCH_GPU
    tasks, open_groups = [], {}
    for r in runs:
        if batch == "auto":
            k = auto_k if gpu and r.triangles_estimate <= max_triangles else 1
        else:
            k = int(batch)
        if k <= 1:
            tasks.append([r])
            continue
        key = (k, tuple(r.config["solver"][s] for s in SHARED_SOLVER_KEYS))
        g = open_groups.setdefault(key, [])
        g.append(r)
        if len(g) == k:
            tasks.append(g)
            open_groups[key] = []
    tasks += [g for g in open_groups.values() if g]
    return sorted(tasks, key=lambda g: g[0].index)


def _item(r, runs_dir: str) -> dict:
    return dict(run_id=r.run_id, index=r.index, factors=r.factors, config=r.config,
                run_dir=os.path.join(runs_dir, r.run_id))


def run_sweep(sweep, out_dir: str, scheduler: str | None = None, workers: int | None = None, log=None,
              dry_run: bool = False, statistics: bool = True, progress: bool | None = None) -> dict:
    """Run a sweep (a SWEEP.toml path, its tables or a Sweep) into out_dir; returns a summary dict.

    scheduler / workers override [cluster]. Runs already done in out_dir's table are skipped.
    dry_run: validate and plan only (with a batch system: the job script), nothing runs.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if isinstance(sweep, specmod.Sweep):
        if scheduler is not None:
            sweep.cluster["scheduler"] = scheduler
            errs = clustermod.check(sweep.cluster, sweep.jobqueue)
            if errs:
                raise ConfigError("\n".join(errs))
        if workers is not None:
            sweep.cluster["workers"] = workers
    elif isinstance(sweep, dict):
        sweep = specmod.load(data=sweep, scheduler=scheduler, workers=workers)
    else:
        sweep = specmod.load(os.fspath(sweep), scheduler=scheduler, workers=workers)
    out_dir = os.path.abspath(out_dir)
    runs_dir = os.path.join(out_dir, RUNS_DIR)
    t0 = time.perf_counter()
    opts = sweep.options
    summary = dict(name=sweep.name, out=out_dir, runs=len(sweep.runs), skipped=0, recovered=0, ran=0, ok=0,
                   failed=0, complete=0, table=os.path.join(out_dir, PARQUET), csv=os.path.join(out_dir, CSV),
                   statistics=[], scheduler=sweep.cluster["scheduler"])
    if dry_run:
        table = ResultsTable(out_dir, sweep.factors) if os.path.isdir(out_dir) else None
        todo = [r for r in sweep.runs if table is None or not table.done(r.run_id)]
        summary.update(skipped=len(sweep.runs) - len(todo), todo=len(todo), dry_run=True)
        log(f"sweep {sweep.name}: {len(sweep.runs)} runs ({', '.join(sweep.factors) or 'the base only'}); "
            f"{len(todo)} to run in {out_dir}")
        for r in sweep.runs[:20]:
            log(f"  {r.index:4d} {r.run_id} {r.label}  (~{r.triangles_estimate:.0f} triangles)")
        if len(sweep.runs) > 20:
            log(f"  ... and {len(sweep.runs) - 20} more")
        how = clustermod.kind(sweep.cluster)
        n = None
        if how == "jobqueue":
            gpu = sweep.jobqueue.get("gpus_per_job", 0) > 0
            n = sweep.jobqueue["jobs"] * sweep.jobqueue.get("gpus_per_job", 0)
        elif how == "local":
            n = clustermod.local_gpus() if sweep.cluster["gpu"] is not False else 0
            n = min(n, sweep.cluster["workers"] or n)
            gpu = n > 0 and any(r.config["solver"]["device"] != "cpu" for r in todo)
        else:
            gpu = False
        tasks = plan_tasks(todo, opts["batch"], gpu, opts["batch_max_triangles"], n or None)
        summary["tasks"] = len(tasks)
        log(f"{len(todo)} runs as {len(tasks)} tasks on {how} workers{' with GPUs' if gpu else ''} "
            f"(sweep.batch = {opts['batch']!r}" + ("; decided by the workers found when it runs)" if how == "address"
                                                  else ")"))
        if how == "jobqueue":
            summary["job_script"] = clustermod.job_script(sweep.cluster, sweep.jobqueue)
        return summary

    os.makedirs(runs_dir, exist_ok=True)
    from ..lab.result import write_json

    write_json(os.path.join(out_dir, PLAN_FILE), sweep.to_json())
    table = ResultsTable(out_dir, sweep.factors, min_write_interval=1.0 if len(sweep.runs) > 2000 else 0.0)
    summary["recovered"] = table.recover(sweep.runs, runs_dir)
    todo = [r for r in sweep.runs if not table.done(r.run_id)]
    summary["skipped"] = len(sweep.runs) - len(todo)
    log(f"sweep {sweep.name}: {len(sweep.runs)} runs ({', '.join(sweep.factors) or 'the base only'}), "
        f"{summary['skipped']} already done" + (f" ({summary['recovered']} recovered from row.json)"
                                                if summary["recovered"] else "") + f", {len(todo)} to run")
    if todo:
        _run_tasks(sweep, todo, table, runs_dir, summary, log, progress)
    table.flush()
    if not os.path.exists(os.path.join(out_dir, PARQUET)) and len(table):
        table.write()
    df = table.frame()
    planned = {r.run_id for r in sweep.runs}
    if not df.empty:
        mine = df[df["run_id"].isin(planned)]
        summary["ok"] = int((mine["task_status"] == "ok").sum())
        summary["failed"] = int((mine["task_status"] != "ok").sum())
        summary["complete"] = int((mine["status"] == "complete").sum()) if "status" in mine.columns else 0
        if statistics and sweep.seed_repeats:
            from .stats import write_statistics

            res = write_statistics(out_dir, mine, sweep.factors, title=f"Sweep {sweep.name}")
            summary["statistics"] = res["files"]
            summary["stats"] = res["stats"]
    summary["wall_seconds"] = time.perf_counter() - t0
    return summary


def _run_tasks(sweep, todo, table, runs_dir, summary, log, progress):
    from distributed import as_completed

    opts = sweep.options
    retries = opts["retries"]
    want_gpu = any(r.config["solver"]["device"] != "cpu" for r in todo)
    with clustermod.client(sweep.cluster, sweep.jobqueue, want_gpu=want_gpu, log=log,
                           allowed_failures=retries) as (client, info):
        tasks = plan_tasks(todo, opts["batch"], info["gpu"], opts["batch_max_triangles"], info.get("workers"))
        options = dict(pin_gpu=info["pin_gpu"], keep_fields=opts["keep_fields"])
        log(f"running {len(todo)} runs as {len(tasks)} tasks on {info['description']} "
            f"(retries {retries}; dashboard {client.dashboard_link if sweep.cluster['dashboard'] else 'off'})")
        futures = {}
        for g in tasks:
            items = [_item(r, runs_dir) for r in g]
            f = client.submit(run_task, items, options, retries=retries, pure=False,
                              key=f"warpfdem-sweep-{g[0].run_id}-{os.urandom(4).hex()}")
            futures[f] = (g, items)
        bar = _Progress(len(todo), progress)
        done = 0
        try:
            for f in as_completed(list(futures)):
                g, items = futures.pop(f)
                try:
                    rows = f.result()
                except Exception as exc:  # retries spent, or the worker died allowed-failures times
                    msg = " / ".join(str(exc).splitlines()) or type(exc).__name__
                    rows = [error_row(it, f"{type(exc).__name__}: {msg}", batch_size=len(items)) for it in items]
                    _write_traceback(items, f)
                for row in rows:
                    table.add(row)
                    done += 1
                    summary["ran"] += 1
                    bar.line(done, _row_line(row, sweep.factors))
                f.release()
        finally:
            bar.close()
            for f in futures:
                f.cancel()


def _write_traceback(items, future):
    import traceback

    try:
        tb = "".join(traceback.format_tb(future.traceback())) if future.traceback() else ""
        text = f"{type(future.exception()).__name__}: {future.exception()}\n{tb}"
    except Exception:  # the scheduler may no longer hold it
        return
    for it in items:
        os.makedirs(it["run_dir"], exist_ok=True)
        with open(os.path.join(it["run_dir"], "error.txt"), "w") as fh:
            fh.write(text)


def _row_line(row: dict, factors) -> str:
    fac = " ".join(f"{k}={specmod._short(row.get(k))}" for k in factors)
    if row.get("task_status") != "ok":
        return f"{row['run_id']} {fac}: FAILED {row.get('error', '')}"
    strength = row.get("bts") if row.get("test") == "bd" else row.get("peak_stress")
    s = f", strength {strength / 1e6:.3f} MPa" if isinstance(strength, float) and math.isfinite(strength) else ""
    again = f", attempt {row['attempts']}" if row.get("attempts", 1) > 1 else ""
    return (f"{row['run_id']} {fac}: {row.get('status')}{s}; {row.get('wall_seconds', float('nan')):.1f} s on "
            f"{row.get('device')}{again}")


class _Progress:
    """A line per finished run on stderr, with a rich progress bar below them on a terminal."""

    def __init__(self, total: int, enabled: bool | None):
        self.total = total
        self.bar = None
        if enabled is None:
            enabled = sys.stderr.isatty()
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                console=Console(stderr=True))
            self.task = self.bar.add_task("runs", total=total)
            self.bar.start()

    def line(self, done: int, text: str):
        msg = f"[{done:{len(str(self.total))}d}/{self.total}] {text}"
        if self.bar is not None:
            self.bar.console.print(msg, markup=False, highlight=False)
            self.bar.update(self.task, completed=done)
        else:
            print(msg, file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.stop()
