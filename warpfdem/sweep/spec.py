"""The sweep file (SWEEP.toml): a base lab-test config and the factors, validated, expanded into runs.

    [sweep]
    base = "../examples/ucs.toml"   # the lab-test config every run starts from (relative to this file)
    seeds = 8                       # repeats over mesh.seed: 8 seeds from seed_start, or a list [1, 5, 9]
    seed_start = 1
    batch = "auto"                  # runs per task in one model (warpfdem.lab.run_batch): auto = 8 small
                                    # specimens on a GPU cluster, 1 on the CPU
    retries = 3                     # a task whose worker died (or that raised outside the run) runs again

    [base.output]                   # tables on top of the base file (any lab-test section and key)
    history_points = 200

    [grid]                          # every combination of these levels ("section.key" = [levels])
    "mesh.element_size" = [0.004, 0.003, 0.002]

    [sample]                        # n points over ranges: method = "lhs" (Latin hypercube) or "random"
    method = "lhs"
    n = 16
    seed = 0
    [sample.ranges]
    "material.cohesion" = [15e6, 30e6]                       # uniform
    "material.mode1_energy" = { lo = 10, hi = 100, log = true }

    [cluster]  /  [jobqueue]        # where the tasks run (warpfdem.sweep.cluster)

The runs are grid x samples x seeds (each factor that is given). A run's identity is a hash
of its result-affecting config (LabConfig.result_keys()): its directory is runs/<run_id> and
a rerun of the sweep skips a run whose row is done. Every problem of the file is reported
at once, a line each, naming `section.key`.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
from dataclasses import dataclass, field

from .. import config as configmod
from ..errors import ConfigError
from ..lab.config import SCHEMA as LAB_SCHEMA
from ..lab.config import validate as validate_lab
from . import cluster as clustermod

SEED_KEY = "mesh.seed"
SAMPLE_METHODS = ("lhs", "random")
#: a run in the sweep writes no pictures and no live progress unless [base.output] asks for them
TASK_OUTPUT_DEFAULTS = {"pictures": False, "progress": False}


def _batch_check(key, v):
    if v == "auto":
        return v
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f'{key} = {v!r}: must be "auto" or an integer >= 1 (runs per task in one model)')
    return v


def _seeds_check(key, v):
    if isinstance(v, list):
        if not v or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in v):
            raise ConfigError(f"{key} = {v!r}: a list of integers >= 0, or a count")
        if len(set(v)) != len(v):
            raise ConfigError(f"{key} = {v!r}: a seed is listed twice")
        return list(v)
    return configmod.integer(0)(key, v)


def _base_check(key, v):
    if isinstance(v, str):
        return v
    raise ConfigError(f"{key} = {v!r}: the path of a lab-test TOML file (relative to the sweep file)")


SWEEP_SCHEMA = {
    "sweep": {
        "name": ("", configmod.string),
        "base": ("", _base_check),
        "seeds": (0, _seeds_check),  # 0 = no seed repeats (the base's mesh.seed)
        "seed_start": (1, configmod.integer(0)),
        "batch": ("auto", _batch_check),
        "batch_max_triangles": (20_000, configmod.integer(1)),  # "auto" batches only specimens this small
        "retries": (3, configmod.integer(0)),
        "keep_fields": (True, configmod.bool_check),  # false: a finished run's run.h5 / XDMF are removed
    },
    "base": {s: ({}, None) for s in LAB_SCHEMA},
    "grid": {},  # free keys: "section.key" = [levels]
    "sample": {
        "method": ("lhs", configmod.choice(*SAMPLE_METHODS)),
        "n": (0, configmod.integer(0)),
        "seed": (0, configmod.integer(0)),
        "ranges": ({}, None),
    },
    "cluster": clustermod.CLUSTER_SCHEMA,
    "jobqueue": clustermod.JOBQUEUE_SCHEMA,
}


@dataclass
class Run:
    """One lab test of the sweep: its factor values, its config tables and its identity."""

    index: int
    factors: dict  # {"section.key": value} (the grid, sample and seed values of this run)
    config: dict  # the lab-test tables (validated, defaults filled)
    run_id: str
    triangles_estimate: float = 0.0

    @property
    def label(self) -> str:
        return " ".join(f"{k}={_short(v)}" for k, v in self.factors.items()) or "base"


@dataclass
class Sweep:
    """A validated sweep: its options, the factor names and the runs."""

    path: str
    name: str
    options: dict  # [sweep]
    cluster: dict  # [cluster]
    jobqueue: dict  # [jobqueue]
    factors: list  # factor column names, in order (grid keys, sample keys, mesh.seed)
    runs: list = field(default_factory=list)
    seed_repeats: bool = False

    def to_json(self) -> dict:
        return dict(path=self.path, name=self.name, options=self.options, cluster=self.cluster,
                    jobqueue=self.jobqueue, factors=self.factors, seed_repeats=self.seed_repeats,
                    runs=[dict(index=r.index, run_id=r.run_id, factors=r.factors) for r in self.runs])


def _short(v):
    return f"{v:.4g}" if isinstance(v, float) else v


def run_id(cfg) -> str:
    """The identity of a run: a hash of its result-affecting config (16 hex digits)."""
    keys = cfg.result_keys()
    text = json.dumps(keys, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def lab_key(name: str, where: str) -> tuple[str, str]:
    """("section", "key") of a "section.key" factor name; ConfigError naming `where` if not a lab-test key."""
    if not isinstance(name, str) or "." not in name:
        raise ConfigError(f"{where}: {name!r} is not a lab-test key: use \"section.key\" (e.g. \"mesh.element_size\")")
    section, key = name.split(".", 1)
    if section not in LAB_SCHEMA:
        close = configmod.closest(section, LAB_SCHEMA)
        hint = f": did you mean {close!r}?" if close else ""
        raise ConfigError(f"{where}: unknown section {section!r} in {name!r}{hint} (known: {', '.join(LAB_SCHEMA)})")
    if key not in LAB_SCHEMA[section]:
        close = configmod.closest(key, LAB_SCHEMA[section])
        hint = f": did you mean '{section}.{close}'?" if close else ""
        raise ConfigError(f"{where}: unknown key {name!r}{hint} (known in [{section}]: "
                          f"{', '.join(LAB_SCHEMA[section])})")
    return section, key


def _flatten_keys(table: dict, prefix: str = "") -> dict:
    """{"mesh.element_size": v} from a TOML table written either as quoted dotted keys or as sub-tables."""
    out = {}
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and "." not in name and name in LAB_SCHEMA:
            out.update(_flatten_keys(v, name + "."))
        else:
            out[name] = v
    return out


def _key_kind(section: str, key: str) -> type:
    """float, int, bool or str: the type of a lab-test key's value (from its default or its check)."""
    default, check = LAB_SCHEMA[section][key]
    if default is not configmod.REQUIRED and default is not None:
        return type(default)
    if check is not None:
        try:
            check("probe", 1.5)
            return float
        except ConfigError:
            return int
    return float


def load(path: str | None = None, data: dict | None = None, scheduler: str | None = None,
         workers: int | None = None) -> Sweep:
    """Read and validate a sweep file (or its tables); returns the Sweep with every run expanded.

    scheduler / workers override [cluster] (the CLI's --scheduler and --workers)."""
    if data is None:
        data = configmod.read_toml(path, "sweep file")
    data = copy.deepcopy(data)
    here = os.path.dirname(os.path.abspath(path)) if path else os.getcwd()
    # the free tables are checked here; check_sections checks the rest
    grid_raw = data.pop("grid", {})
    out, errors = configmod.check_sections(data, {k: v for k, v in SWEEP_SCHEMA.items() if k != "grid"})
    if not isinstance(grid_raw, dict):
        errors.append("[grid] must be a table of \"section.key\" = [levels]")
        grid_raw = {}
    opts = out.get("sweep", {})
    # cluster and jobqueue
    cl, jq = out.get("cluster", {}), out.get("jobqueue", {})
    if scheduler is not None:
        cl["scheduler"] = scheduler
    if workers is not None:
        try:
            cl["workers"] = configmod.integer(0)("--workers", workers)
        except ConfigError as exc:
            errors.append(str(exc))
    errors += clustermod.check(cl, jq, raw_jobqueue=data.get("jobqueue"))
    # the base config
    base = {}
    if opts.get("base"):
        base_path = opts["base"] if os.path.isabs(opts["base"]) else os.path.join(here, opts["base"])
        try:
            base = configmod.read_toml(base_path, "sweep.base")
        except ConfigError as exc:
            errors.append(str(exc))
        opts["base_path"] = base_path
    for section, table in out.get("base", {}).items():
        if not isinstance(table, dict):
            errors.append(f"[base.{section}] must be a table")
            continue
        base.setdefault(section, {}).update(table)
    if not base:
        errors.append("sweep.base: give the base lab-test config (a TOML path) or [base.<section>] tables")
    for key, value in TASK_OUTPUT_DEFAULTS.items():
        base.setdefault("output", {}).setdefault(key, value)
    # the factors
    grid = {}
    for name, levels in _flatten_keys(grid_raw).items():
        try:
            lab_key(name, f"grid.{name}")
        except ConfigError as exc:
            errors.append(str(exc))
            continue
        if not isinstance(levels, list) or not levels:
            errors.append(f"grid.{name} = {levels!r}: a non-empty list of levels")
            continue
        if len({json.dumps(v, sort_keys=True) for v in levels}) != len(levels):
            errors.append(f"grid.{name} = {levels!r}: a level is listed twice")
            continue
        grid[name] = levels
    sample = out.get("sample", {})
    ranges = _check_ranges(sample.get("ranges", {}), errors) if sample else {}
    if sample and sample.get("n", 0) > 0 and not ranges:
        errors.append("sample.n > 0 needs [sample.ranges] (\"section.key\" = [lo, hi])")
    if ranges and sample.get("n", 0) == 0:
        errors.append("[sample.ranges] given: set sample.n (the number of sample points) > 0")
    seeds = opts.get("seeds", 0)
    seed_list = seeds if isinstance(seeds, list) else list(range(opts.get("seed_start", 1),
                                                                 opts.get("seed_start", 1) + (seeds or 0)))
    clash = [k for k in (*grid, *ranges) if k == SEED_KEY and seed_list]
    if clash:
        errors.append(f"grid.{SEED_KEY} and sweep.seeds both set the mesh seed: use one of them")
    both = sorted(set(grid) & set(ranges))
    if both:
        errors.append(f"{both[0]} is both in [grid] and in [sample.ranges]: use one of them")
    if errors:
        raise ConfigError("\n".join(dict.fromkeys(errors)))

    # expand: grid x samples x seeds
    grid_points = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else [{}]
    sample_points = _sample(ranges, sample["n"], sample["method"], sample["seed"]) if ranges else [{}]
    seed_points = [{SEED_KEY: s} for s in seed_list] if seed_list else [{}]
    factors = list(grid) + list(ranges) + ([SEED_KEY] if seed_list else [])
    runs, seen = [], {}
    for g, s, r in itertools.product(grid_points, sample_points, seed_points):
        fac = {**g, **s, **r}
        tables = copy.deepcopy(base)
        for name, value in fac.items():
            section, key = name.split(".", 1)
            tables.setdefault(section, {})[key] = value
        i = len(runs)
        where = f"run {i} ({' '.join(f'{k}={_short(v)}' for k, v in fac.items()) or 'base'})"
        try:
            cfg = validate_lab(tables)
        except ConfigError as exc:
            errors += [f"{where}: {line}" for line in str(exc).splitlines()]
            continue
        rid = run_id(cfg)
        if rid in seen:
            errors.append(f"{where} has the same result-affecting config as run {seen[rid]}: a factor that does "
                          "not change the result (e.g. solver.device, output.dir) cannot be swept")
            continue
        seen[rid] = i
        runs.append(Run(index=i, factors=fac, config=cfg.to_dict(), run_id=rid,
                        triangles_estimate=estimate_triangles(cfg)))
    if errors:
        raise ConfigError("\n".join(dict.fromkeys(errors)))
    name = opts.get("name") or (os.path.splitext(os.path.basename(path))[0] if path else "sweep")
    return Sweep(path=os.path.abspath(path) if path else "", name=name, options=opts, cluster=cl, jobqueue=jq,
                 factors=factors, runs=runs, seed_repeats=bool(seed_list))


def _check_ranges(raw, errors) -> dict:
    """{"section.key": (lo, hi, log, kind)} from [sample.ranges]; problems appended to errors."""
    if not isinstance(raw, dict):
        errors.append("sample.ranges must be a table of \"section.key\" = [lo, hi]")
        return {}
    out = {}
    for name, r in _flatten_keys(raw).items():
        where = f"sample.ranges.{name}"
        try:
            section, key = lab_key(name, where)
        except ConfigError as exc:
            errors.append(str(exc))
            continue
        kind = _key_kind(section, key)
        if kind not in (float, int):
            errors.append(f"{where}: {name} is not a number ({kind.__name__}): sweep it in [grid]")
            continue
        log = False
        if isinstance(r, dict):
            unknown = set(r) - {"lo", "hi", "log"}
            if unknown or not {"lo", "hi"} <= set(r):
                errors.append(f"{where} = {r!r}: [lo, hi] or {{ lo = ..., hi = ..., log = true }}")
                continue
            log, r = r.get("log", False), [r["lo"], r["hi"]]
            if not isinstance(log, bool):
                errors.append(f"{where}.log = {log!r}: must be true or false")
                continue
        if (not isinstance(r, list) or len(r) != 2 or
                not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in r)
                or not r[0] < r[1]):
            errors.append(f"{where} = {r!r}: must be [lo, hi] with lo < hi")
            continue
        if log and r[0] <= 0:
            errors.append(f"{where}: a log range needs lo > 0 (got {r[0]!r})")
            continue
        out[name] = (float(r[0]), float(r[1]), log, kind)
    return out


def _sample(ranges: dict, n: int, method: str, seed: int) -> list[dict]:
    """n points over the ranges: a Latin hypercube (scipy.stats.qmc) or independent uniform draws."""
    import numpy as np

    d = len(ranges)
    if method == "lhs":
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=d, seed=seed).random(n)
    else:
        u = np.random.default_rng(seed).random((n, d))
    points = []
    for row in u:
        p = {}
        for (name, (lo, hi, log, kind)), x in zip(ranges.items(), row):
            v = math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo))) if log else lo + x * (hi - lo)
            p[name] = int(round(v)) if kind is int else float(v)
        points.append(p)
    return points


def estimate_triangles(cfg) -> float:
    """About how many triangles the specimen's mesh has (area / that of an equilateral triangle of side h)."""
    t, h = cfg.test, cfg.mesh.element_size
    area = math.pi * t.diameter ** 2 / 4.0 if t.kind == "bd" else t.width * t.height
    return area / (math.sqrt(3.0) / 4.0 * h * h)
