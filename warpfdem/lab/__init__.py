"""The laboratory-test layer: typed configs, specimens, the one run loop, measurements, results.

    result = lab.run_lab("examples/ucs.toml", {"mesh.seed": 3}, out_dir="runs/ucs")   # -> LabResult
    df = lab.read_history("runs/ucs")                      # pandas, units in df.attrs["units"]
    cfg = lab.load_config("examples/ucs.toml", ["mesh.seed=3"])                     # a typed LabConfig
    results = lab.run_batch([cfg_a, cfg_b])                # a batch: K specimens in one model
"""
from __future__ import annotations

import logging

from .config import LabConfig, load as load_config, validate as validate_config
from .result import LabResult
from .run import BatchError, LabRun
from .specimen import Specimen


def run_lab(config, overrides=(), out_dir: str | None = None, device=None, resume: bool = False,
            interval: int | None = None) -> LabResult:
    """Run one lab test and return its LabResult.

    config: a TOML path, a dict of tables or a LabConfig; overrides: {"section.key": value}
    or "section.key=value" strings (the CLI's --set); out_dir: the run directory
    (default output.dir).
    """
    import copy
    import os

    from ..config import apply_overrides, read_toml

    if isinstance(config, LabConfig):
        data = config.to_dict()
    elif isinstance(config, dict):
        data = copy.deepcopy(config)
    else:
        data = read_toml(os.fspath(config), "config file")
    if isinstance(overrides, dict):
        for dotted, value in overrides.items():
            section, key = dotted.split(".", 1)
            data.setdefault(section, {})[key] = value
    else:
        apply_overrides(data, overrides)
    cfg = validate_config(data)
    return LabRun([cfg], device=device, out_dirs=[out_dir or cfg.output.dir], resume=resume, interval=interval).run()[0]


def read_history(run_dir, table: str = "history"):
    """A run directory's history (table="history") or crack events ("crack_events") as a pandas
    DataFrame; its columns' units (units.json) are in `df.attrs["units"]`, the sign convention in
    `df.attrs["sign_convention"]`."""
    import json
    import os

    import pandas as pd

    from . import files

    name = {"history": files.HISTORY_FILE, "crack_events": files.EVENTS_FILE}.get(table)
    if name is None:
        raise ValueError(f"table {table!r}: 'history' or 'crack_events'")
    df = pd.read_csv(os.path.join(run_dir, name))
    units_path = os.path.join(run_dir, files.UNITS_FILE)
    if os.path.isfile(units_path):
        with open(units_path) as f:
            units = json.load(f)
        df.attrs["units"] = units.get(name, {})
        df.attrs["sign_convention"] = units.get("sign_convention", "")
    return df


def build_specimen(config, device=None) -> Specimen:
    """The Specimen of one config (a dict of tables or a LabConfig) in a finalized model of its own
    (`.model`); what tests and studies step by hand."""
    from .specimen import build_model

    spec = Specimen.from_config(validate_config(config))
    build_model([spec], device)
    return spec


#: how many times the calibration's and the sweep's batches run again, with the gap doubled, where
#: their specimens came within contact range of each other (run_batch respace), before they fail on it
BATCH_RESPACE = 1


def run_batch(configs, device=None, interval: int | None = None, gap: float | None = None, out_dirs=None,
              log=None, respace: int = 0) -> list[LabResult]:
    """The lab tests of K configurations side by side in one model (warpfdem.lab.run); one LabResult each.

    respace: where specimens come within contact range of each other (BatchError: a fragment thrown
    sideways before its test ended), run the batch again from the start with the gap doubled, up to
    this many times (logged as a warning), instead of raising at once.
    """
    for attempt in range(respace + 1):
        run = LabRun(list(configs), device=device, interval=interval, gap=gap, out_dirs=out_dirs, log=log)
        try:
            return run.run()
        except BatchError as err:
            if attempt == respace or len(run.slots) < 2:
                raise
            used = run.slots[1][0] - run.slots[0][1]
            gap = max(2.0 * used, max(b - a for a, b in run.slots))
            logging.getLogger(__name__).warning("%s: running the batch again with a gap of %.4g m", err, gap)


__all__ = ["LabConfig", "LabResult", "LabRun", "BatchError", "Specimen", "load_config", "validate_config",
           "run_lab", "run_batch", "build_specimen", "read_history"]
