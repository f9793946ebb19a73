"""The laboratory-test layer: typed configs, specimens, the one run loop, measurements, results.

    cfg = lab.load_config("examples/ucs.toml", ["mesh.seed=3"])
    result = lab.run_lab(cfg, out_dir="runs/ucs")          # -> LabResult
    results = lab.LabRun([cfg_a, cfg_b]).run()             # a batch: K specimens in one model
"""
from __future__ import annotations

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


def build_specimen(config, device=None) -> Specimen:
    """The Specimen of one config (a dict of tables or a LabConfig) in a finalized model of its own
    (`.model`); what tests and studies step by hand."""
    from .specimen import build_model

    spec = Specimen.from_config(validate_config(config))
    build_model([spec], device)
    return spec


def run_batch(configs, device=None, interval: int | None = None, gap: float | None = None, out_dirs=None,
              log=None) -> list[LabResult]:
    """The lab tests of K configurations side by side in one model (warpfdem.lab.run); one LabResult each."""
    return LabRun(list(configs), device=device, interval=interval, gap=gap, out_dirs=out_dirs, log=log).run()


__all__ = ["LabConfig", "LabResult", "LabRun", "BatchError", "Specimen", "load_config", "validate_config",
           "run_lab", "run_batch", "build_specimen"]
