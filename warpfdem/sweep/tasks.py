"""What a Dask worker runs: one task = one lab test (or K small ones batched in one model), one row each.

A task is a plain function of plain data (picklable, no driver state): it runs the lab test
with warpfdem.lab.run_lab (run_batch for K > 1) into the run's directory and returns the rows.
A row is the run's factors, its LabResult flattened (nested dicts as `broken_joints.total`
columns, lists as JSON text, the config as JSON text) and what the sweep knows about the task
(status, error, attempts, worker, wall time). Each row is also written to the run directory
as row.json, so a row is never lost between a finished task and the table.

Failures: a WarpFDEMError (a config a run refuses, a scene too large for the device, a batch
whose specimens touched) is the run's own answer, deterministic: it becomes an error row at
once. Anything else (an OSError of a shared file system, an unexpected exception) is raised
to Dask, which runs the task again (submit's retries) and, past them, the driver writes the
error row. A worker killed mid-task is Dask's to reschedule (distributed.scheduler.
allowed-failures); the new attempt of a single run continues from the run's last checkpoint
(output.checkpoint_every) when the killed one left one, to the same bits on the CPU.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import os
import re
import socket
import time

ROW_FILE = "row.json"  # in each run directory: the run's row, once its task is done
ATTEMPT_FILE = "attempt.json"  # in each run directory: the current attempt (number, pid, worker)

#: LabResult keys that stay out of the table (crack_events.csv holds the cumulative events; units are constants)
DROPPED = ("crack_events_cumulative", "units", "sign_convention")
#: the sweep's own columns, first in the table (then the factors, then the LabResult's)
META_COLUMNS = ("run_id", "run_index", "task_status", "error", "attempts", "batch_size", "task_wall_seconds",
                "worker", "host", "finished_at", "run_dir")


def _float_fields() -> set:
    from ..lab.result import LabResult

    return {f.name for f in dataclasses.fields(LabResult) if str(f.type).startswith("float")}


def flatten(summary: dict) -> dict:
    """A LabResult's to_json() as one flat row: nested dicts as "key.sub" columns, lists and deeper
    tables as JSON text, the config as JSON text, NaN (not None) for a missing float."""
    floats = _float_fields()
    row = {}
    for k, v in summary.items():
        if k in DROPPED:
            continue
        if k == "config":
            row[k] = json.dumps(v, sort_keys=True)
        elif isinstance(v, dict):
            for kk, vv in v.items():
                row[f"{k}.{kk}"] = json.dumps(vv) if isinstance(vv, (list, dict)) else vv
        elif isinstance(v, list):
            row[k] = json.dumps(v)
        elif v is None and k in floats:
            row[k] = float("nan")
        elif v is None:
            continue  # an optional table (bd_crack_origin of a UCS, batch of a single run)
        else:
            row[k] = v
    return row


def write_json_atomic(path: str, data):
    from ..lab.result import write_json

    write_json(path, data)


def _attempt(run_dir: str, worker: str) -> int:
    """Count this attempt of the run (attempt.json: number, pid, host, worker, started)."""
    path = os.path.join(run_dir, ATTEMPT_FILE)
    n = 0
    try:
        with open(path) as f:
            n = int(json.load(f).get("attempt", 0))
    except (OSError, ValueError, AttributeError, TypeError):
        pass
    write_json_atomic(path, dict(attempt=n + 1, pid=os.getpid(), host=socket.gethostname(), worker=worker,
                                 started=_now()))
    return n + 1


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _worker():
    try:
        from distributed import get_worker

        w = get_worker()
        return str(w.address), w.name
    except (ImportError, ValueError):
        return "", None


def _pinned_device(solver_device: str, worker_name) -> str | None:
    """cuda:<i> for a worker that shares the host's GPUs with others (no dask-cuda): i from its name."""
    if solver_device not in ("auto", "cuda") or worker_name is None:
        return None
    m = re.search(r"(\d+)$", str(worker_name))
    if not m:
        return None
    from .cluster import local_gpus

    n = local_gpus()
    return f"cuda:{int(m.group(1)) % n}" if n else None


def _drop_fields(run_dir: str):
    import shutil

    for name in ("run.h5", "run.xdmf"):
        p = os.path.join(run_dir, name)
        if os.path.exists(p):
            os.remove(p)
    shutil.rmtree(os.path.join(run_dir, "run_xdmf"), ignore_errors=True)


def error_row(item: dict, message: str, attempts: int = 0, worker: str = "", wall: float = float("nan"),
              batch_size: int = 1) -> dict:
    """The row of a run that produced no result: its factors, its error and what its config said."""
    cfg = item["config"]
    return dict(run_id=item["run_id"], run_index=item["index"], **item["factors"], task_status="error",
                error=message, attempts=attempts, batch_size=batch_size, task_wall_seconds=wall, worker=worker,
                host=socket.gethostname() if worker else "", finished_at=_now(), run_dir=item["run_dir"],
                test=cfg["test"]["kind"], status="error", device=cfg["solver"]["device"],
                config=json.dumps(cfg, sort_keys=True))


def run_task(items: list[dict], options: dict) -> list[dict]:
    """Run the lab tests of one task; one row per item.

    items: dict(run_id, index, factors, config, run_dir) each; options: dict(pin_gpu, keep_fields).
    """
    from ..errors import WarpFDEMError
    from ..lab import BATCH_RESPACE, files, run_batch, run_lab

    t0 = time.perf_counter()
    address, name = _worker()
    for it in items:
        os.makedirs(it["run_dir"], exist_ok=True)
    attempts = [_attempt(it["run_dir"], address) for it in items]
    device = _pinned_device(items[0]["config"]["solver"]["device"], name) if options.get("pin_gpu") else None
    K = len(items)
    try:
        if K == 1:
            it = items[0]
            result = None
            if os.path.isfile(os.path.join(it["run_dir"], files.CHECKPOINT_FILE)):
                try:  # an earlier attempt was killed: continue from its checkpoint
                    result = run_lab(it["config"], out_dir=it["run_dir"], device=device, resume=True)
                except Exception:  # noqa: BLE001  a checkpoint that cannot be resumed (refused, damaged):
                    result = None  # the run starts again from the beginning, as it would without one
            if result is None:
                files.claim_run_dir(it["run_dir"], overwrite=True)
                result = run_lab(it["config"], out_dir=it["run_dir"], device=device)
            results = [result]
        else:
            for it in items:
                files.claim_run_dir(it["run_dir"], overwrite=True)
            results = run_batch([it["config"] for it in items], device=device,
                                out_dirs=[it["run_dir"] for it in items], respace=BATCH_RESPACE)
    except WarpFDEMError as exc:  # the run's own verdict: the same on every attempt
        msg = " / ".join(str(exc).splitlines()) or type(exc).__name__
        rows = [error_row(it, f"{type(exc).__name__}: {msg}", a, address, time.perf_counter() - t0, K)
                for it, a in zip(items, attempts)]
        for it, row in zip(items, rows):
            write_json_atomic(os.path.join(it["run_dir"], ROW_FILE), row)
        return rows
    wall = time.perf_counter() - t0
    rows = []
    for it, a, r in zip(items, attempts, results):
        row = dict(run_id=it["run_id"], run_index=it["index"], **it["factors"], task_status="ok", error="",
                   attempts=a, batch_size=K, task_wall_seconds=wall, worker=address, host=socket.gethostname(),
                   finished_at=_now(), run_dir=it["run_dir"])
        row.update(flatten(r.to_json()))
        if not options.get("keep_fields", True):
            _drop_fields(it["run_dir"])
        write_json_atomic(os.path.join(it["run_dir"], ROW_FILE), row)
        rows.append(row)
    return rows
