"""The sweep's results table: one row per run, written as Parquet and CSV after every finished run.

Each write goes to a temporary file that is then renamed over the table, so a reader (or a
driver killed mid-write) sees the table before or after a row, never half a row. The table
keeps every row it ever held (a row of a run no longer in the sweep file stays); a row is
replaced only by a newer row of the same run (a failed run that is run again).
"""
from __future__ import annotations

import json
import math
import os
import time

from .tasks import META_COLUMNS, ROW_FILE

PARQUET = "results.parquet"
CSV = "results.csv"
UNITS = "units.json"


class ResultsTable:
    """The rows of a sweep directory (results.parquet, else results.csv), by run_id."""

    def __init__(self, out_dir: str, factors: list | None = None, min_write_interval: float = 0.0):
        self.dir = out_dir
        self.factors = list(factors or [])
        self.rows: dict[str, dict] = {}
        self.min_write_interval = min_write_interval
        self._last_write = 0.0
        self._dirty = False
        for row in read_rows(out_dir):
            self.rows[str(row["run_id"])] = row

    def __len__(self):
        return len(self.rows)

    def done(self, run_id: str) -> bool:
        """The run has a row without an error (its test ran to a result; a failed run runs again)."""
        row = self.rows.get(run_id)
        return row is not None and row.get("task_status") == "ok"

    def add(self, row: dict, write: bool = True):
        row = dict(row)
        rd = row.get("run_dir")
        if isinstance(rd, str) and os.path.isabs(rd):
            try:
                row["run_dir"] = os.path.relpath(rd, self.dir)
            except ValueError:  # another drive
                pass
        self.rows[str(row["run_id"])] = row
        self._dirty = True
        if write and time.monotonic() - self._last_write >= self.min_write_interval:
            self.write()

    def recover(self, runs, runs_dir: str) -> int:
        """Adopt the row.json of planned runs whose task finished but whose row never reached the table."""
        n = 0
        for r in runs:
            if self.done(r.run_id):
                continue
            path = os.path.join(runs_dir, r.run_id, ROW_FILE)
            try:
                with open(path) as f:
                    row = json.load(f)
            except (OSError, ValueError):
                continue
            if isinstance(row, dict) and row.get("run_id") == r.run_id and row.get("task_status") == "ok":
                row = {k: (float("nan") if v is None else v) for k, v in row.items()}
                self.add(row, write=False)
                n += 1
        if n:
            self.write()
        return n

    def frame(self):
        """The table as a pandas DataFrame (rows in run order; the sweep's columns, the factors, the rest)."""
        import pandas as pd

        rows = sorted(self.rows.values(), key=lambda r: (_num(r.get("run_index")), str(r.get("run_id"))))
        df = pd.DataFrame(rows)
        if df.empty:
            return df
        lead = [c for c in (*META_COLUMNS[:2], *self.factors, *META_COLUMNS[2:]) if c in df.columns]
        return df[lead + [c for c in df.columns if c not in lead]]

    def write(self):
        """Write results.parquet and results.csv atomically (temporary file + rename)."""
        df = _arrow_safe(self.frame())
        os.makedirs(self.dir, exist_ok=True)
        for name, writer in ((PARQUET, lambda p: df.to_parquet(p, index=False)),
                             (CSV, lambda p: df.to_csv(p, index=False))):
            path = os.path.join(self.dir, name)
            tmp = f"{path}.tmp{os.getpid()}"
            writer(tmp)
            os.replace(tmp, path)
        if not os.path.exists(os.path.join(self.dir, UNITS)):
            _write_units(self.dir)
        self._last_write = time.monotonic()
        self._dirty = False

    def flush(self):
        if self._dirty:
            self.write()


def _num(v):
    try:
        f = float(v)
        return f if math.isfinite(f) else math.inf
    except (TypeError, ValueError):
        return math.inf


def _arrow_safe(df):
    """Columns that Arrow cannot type as one (e.g. text in some rows, numbers in others) become text."""
    import pandas as pd

    for c in df.columns:
        if df[c].dtype == object:
            kinds = {type(v) for v in df[c] if v is not None and not (isinstance(v, float) and math.isnan(v))}
            if len(kinds) > 1 and not kinds <= {int, float} and not kinds <= {bool}:
                df[c] = [None if (v is None or (isinstance(v, float) and math.isnan(v))) else
                         (v if isinstance(v, str) else json.dumps(v)) for v in df[c]]
    return pd.DataFrame(df)


def read_rows(out_dir: str) -> list[dict]:
    """The rows of a sweep directory's table (Parquet first, CSV if there is no Parquet), as dicts."""
    import pandas as pd

    p, c = os.path.join(out_dir, PARQUET), os.path.join(out_dir, CSV)
    if os.path.isfile(p):
        df = pd.read_parquet(p)
    elif os.path.isfile(c):
        df = pd.read_csv(c)
    else:
        return []
    if "run_id" not in df.columns:
        return []
    return df.to_dict("records")


def read_table(out_dir: str):
    """A sweep directory's results as a pandas DataFrame (units of the LabResult columns in df.attrs["units"])."""
    import pandas as pd

    p = os.path.join(out_dir, PARQUET)
    df = pd.read_parquet(p) if os.path.isfile(p) else pd.read_csv(os.path.join(out_dir, CSV))
    try:
        with open(os.path.join(out_dir, UNITS)) as f:
            df.attrs["units"] = json.load(f)
    except (OSError, ValueError):
        pass
    return df


def _write_units(out_dir: str):
    from ..lab.result import UNITS as RESULT_UNITS
    from ..lab.result import write_json

    write_json(os.path.join(out_dir, UNITS), dict(RESULT_UNITS, task_wall_seconds="s"))
