"""The run directory of a lab test: its file names, the saved config, the tables beside run.h5."""
from __future__ import annotations

import json
import os

import numpy as np

from ..errors import ConfigError
from ..io import write_history_csv
from .config import LabConfig
from .measure import EVENT_COLUMNS, HISTORY_UNITS
from .result import SIGN_CONVENTION, write_json

CHECKPOINT_FILE = "checkpoint.npz"  # every output.checkpoint_every history rows
CONFIG_FILE = "config.json"  # the validated config, saved at the start (what --resume DIR runs)
SUMMARY_FILE = "summary.json"
HISTORY_FILE = "history.csv"
EVENTS_FILE = "crack_events.csv"
RUN_FILE = "run.h5"
LOG_FILE = "run.log"
UNITS_FILE = "units.json"  # the units of history.csv's and crack_events.csv's columns
EVENTS_GROUP = "crack_events"  # in run.h5


def save_config(out_dir, cfg: LabConfig) -> str:
    """Write the validated config to out_dir/config.json (atomically); returns the path."""
    path = os.path.join(out_dir, CONFIG_FILE)
    write_json(path, cfg.to_dict())
    return path


def saved_config(out_dir) -> dict:
    """The config a run directory was started with (its config.json), not yet validated."""
    path = os.path.join(out_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise ConfigError(f"--resume {out_dir}: no {CONFIG_FILE} there (not a warpfdem run directory?)")
    try:
        with open(path) as f:
            data = json.load(f)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--resume {out_dir}: {CONFIG_FILE} is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--resume {out_dir}: {CONFIG_FILE} does not hold a config table")
    return data


def event_columns(events: list[dict]) -> dict:
    """The crack events as {column: 1-D array} (run.h5's crack_events group)."""
    return {c: np.array([e[c] for e in events], dtype=np.int64 if c in ("joint", "step", "mode") else np.float64)
            for c in EVENT_COLUMNS}


def write_tables(out_dir, rows: list[dict], events: list[dict]):
    """history.csv and crack_events.csv of one specimen, and units.json: their columns' units and signs."""
    write_history_csv(os.path.join(out_dir, HISTORY_FILE), rows)
    write_history_csv(os.path.join(out_dir, EVENTS_FILE), events, columns=list(EVENT_COLUMNS))
    cols = list(rows[0]) if rows else []
    write_json(os.path.join(out_dir, UNITS_FILE), {
        HISTORY_FILE: {c: HISTORY_UNITS.get(c, "") for c in cols}, EVENTS_FILE: dict(EVENT_COLUMNS),
        "sign_convention": SIGN_CONVENTION})


def finished_status(out_dir) -> str | None:
    """The status of a run directory whose test has ended (its summary.json), else None."""
    from .result import status_ended

    path = os.path.join(out_dir, SUMMARY_FILE)
    try:
        with open(path) as f:
            status = json.load(f).get("status", "incomplete")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(status, str):
        return None
    return status if status_ended(status) else None


#: what makes a directory a run directory
RUN_MARKERS = (SUMMARY_FILE, RUN_FILE, CHECKPOINT_FILE, CONFIG_FILE)
#: what a run writes into its directory (removed by claim_run_dir(overwrite=True))
RUN_OUTPUTS = RUN_MARKERS + (HISTORY_FILE, EVENTS_FILE, LOG_FILE, UNITS_FILE, "run.xdmf", "run.h5.lock", "stress_strain.png",
                             "stress_strain.svg", "fracture.png")


def claim_run_dir(out_dir, overwrite: bool = False):
    """Make out_dir ready for a new run: refuse one that holds a run (naming its status and what to do)
    unless overwrite, which first removes that run's files (so no old picture stays beside new data)."""
    import shutil

    held = [n for n in RUN_MARKERS if os.path.exists(os.path.join(out_dir, n))]
    if not held:
        return
    if not overwrite:
        status = finished_status(out_dir)
        what = f"a finished run ({status})" if status else "an unfinished run"
        hint = "" if status else f", `warpfdem run --resume {out_dir}` to continue it"
        raise ConfigError(f"{out_dir} already holds {what}: pass --overwrite to replace it{hint}, or --out "
                          "another directory")
    for name in RUN_OUTPUTS:
        p = os.path.join(out_dir, name)
        if os.path.isfile(p):
            os.unlink(p)
    shutil.rmtree(os.path.join(out_dir, "run_xdmf"), ignore_errors=True)
