"""Parameter sweeps and mesh-seed statistics of lab tests on Dask (dask.distributed).

    from warpfdem import sweep
    s = sweep.load("studies/seed_scatter/ucs.toml")        # a validated Sweep: s.runs, s.factors
    summary = sweep.run_sweep(s, "runs/ucs_seeds")          # LocalCluster by default; scheduler="tcp://..."
    df = sweep.read_table("runs/ucs_seeds")                 # one row per run (pandas)
    st = sweep.seed_statistics(df, s.factors)               # mean, std, 95 % t-interval per level

`warpfdem sweep SWEEP.toml --out DIR [--scheduler local | ADDRESS | slurm | pbs | lsf]` is the
same from the command line. The pieces: `spec` (the sweep file, its validation and the runs),
`cluster` (LocalCluster / LocalCUDACluster / a running scheduler / dask-jobqueue), `tasks`
(what a worker runs: one lab test, or K batched, to one row each), `table` (the Parquet + CSV
table), `stats` (seed statistics and figures), `driver` (run_sweep).
"""
from __future__ import annotations

from .driver import plan_tasks, run_sweep
from .spec import Run, Sweep, load, run_id
from .stats import seed_statistics, t_interval, write_statistics
from .table import ResultsTable, read_table

__all__ = ["Run", "Sweep", "load", "run_id", "run_sweep", "plan_tasks", "read_table", "ResultsTable",
           "seed_statistics", "t_interval", "write_statistics"]
