"""LabResult: what one lab test answered, the one place the summary's keys are written."""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

#: the unit of every summary key that has one (the rest are counts, ratios or text)
UNITS = {
    "confining_pressure": "Pa", "platen_velocity": "m/s", "time_step": "s", "peak_stress": "Pa",
    "peak_strain": "", "ucs": "Pa", "bts": "Pa", "peak_load_per_thickness": "N/m",
    "youngs_modulus": "Pa", "apparent_youngs_modulus": "Pa", "E_avg": "Pa", "E_tan50": "Pa", "E_sec50": "Pa",
    "apparent_E_tan50": "Pa", "apparent_E_sec50": "Pa", "crack_initiation_stress": "Pa",
    "crack_damage_stress": "Pa", "crack_length": "m", "simulated_time": "s", "energy_balance_error": "",
    "wall_seconds": "s", "crack_energy": "J/m",
}
HISTORY_SIGN_CONVENTION = ("compression positive; lateral strain negative in expansion; volumetric strain = "
                           "axial + lateral (in-plane)")
SIGN_CONVENTION = f"lab curves (history, summary): {HISTORY_SIGN_CONVENTION}; fields (run.h5 stress): tension positive"


def json_safe(x, strict: bool = True):
    """x with numpy scalars as Python numbers and non-finite floats as None (strict JSON); strict=False
    keeps them (Python's json writes and reads NaN back: the calibration's cache)."""
    if hasattr(x, "to_json"):
        return x.to_json()
    if isinstance(x, dict):
        return {k: json_safe(v, strict) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v, strict) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist(), strict)
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return json_safe(x.item(), strict)
    if strict and isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path, data):
    """Write data as JSON atomically (a temporary file, then a rename)."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(json_safe(data), f, indent=2)
        os.replace(tmp, path)
    except OSError as exc:
        raise OSError(exc.errno, f"{path}: could not be written ({exc.strerror or exc}); the disk may be full") from None
    finally:  # a failed write (a full disk) leaves the old file and no temporary
        if os.path.exists(tmp):
            os.unlink(tmp)


NAN = float("nan")


#: the status of a test stopped at test.stop_above_stress begins so (its peak is a lower bound)
CENSORED = "censored"


def status_ended(status: str) -> bool:
    """Whether a run with this status has finished its test (complete, at its strain limit, or censored
    at its stress cap: test.stop_above_stress)."""
    return status == "complete" or status.startswith(("strain limit", CENSORED))


@dataclass
class LabResult:
    """The result of one lab test (one specimen of a LabRun). Units SI (see UNITS).

    status: "complete" (past the post-peak drop), "strain limit: ..." (the test reached
    test.max_axial_strain before a post-peak drop), "censored: ..." (its stress passed
    test.stop_above_stress: the peak a lower bound), "incomplete: step limit ..." (solver.max_steps
    before the test ended), "stopped: ..." (a blow-up), or "incomplete" (still running, killed).
    """

    test: str
    status: str = "incomplete"
    # strengths
    peak_stress: float = NAN  # peak axial stress (BD: P/D)
    peak_strain: float = NAN
    ucs: float | None = None  # UCS: the peak axial stress
    bts: float | None = None  # BD: 2 P / (pi D)
    peak_load_per_thickness: float | None = None  # BD: P [N/m]
    confining_pressure: float = 0.0
    # deformability (ISRM)
    youngs_modulus: float = NAN  # E_avg, 3-D
    poisson_ratio: float = NAN
    apparent_youngs_modulus: float = NAN  # plane-strain E'
    apparent_poisson_ratio: float = NAN
    E_avg: float = NAN
    E_tan50: float = NAN
    E_sec50: float = NAN
    apparent_E_tan50: float = NAN
    apparent_E_sec50: float = NAN
    elastic_fit_r2: float = NAN
    # crack thresholds and fracture
    crack_initiation_stress: float = NAN
    crack_damage_stress: float = NAN
    crack_damage_volumetric_strain: float = NAN
    broken_joints: dict = field(default_factory=dict)
    crack_length: float = 0.0
    crack_events: int = 0
    crack_energy: float = 0.0
    crack_events_cumulative: dict = field(default_factory=dict)
    patterns: dict = field(default_factory=dict)
    bd_crack_origin: dict | None = None
    quasi_static: dict = field(default_factory=dict)
    # the run
    platen_velocity: float = NAN
    loading: dict = field(default_factory=dict)  # the speed programme (test.loading): speeds, when it slowed
    time_step: float = NAN
    steps: int = 0
    simulated_time: float = 0.0
    history_rows: int = 0
    post_peak_rows: int = 0
    triangles: int = 0
    joints: int = 0
    device: str = ""
    precision: str = ""
    energy_balance_error: float = NAN
    wall_seconds: float = 0.0
    phase_seconds: dict = field(default_factory=dict)
    loop_counters: dict = field(default_factory=dict)
    resumed_at_steps: list = field(default_factory=list)
    batch: dict | None = None
    warnings: list = field(default_factory=list)
    config: dict = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return self.status == "complete"

    @property
    def test_ended(self) -> bool:
        """The test reached its end (past the post-peak drop, or its strain limit): nothing to resume."""
        return status_ended(self.status)

    @property
    def strength(self) -> float:
        """The test's strength: bts for a BD, else the peak axial stress [Pa]."""
        return self.bts if self.test == "bd" else self.peak_stress

    def to_json(self) -> dict:
        """The summary (summary.json): every field, strict JSON, with the units and sign convention."""
        out = dataclasses.asdict(self)
        out["units"] = {k: u for k, u in UNITS.items() if k in out and u}
        out["sign_convention"] = SIGN_CONVENTION
        return json_safe(out)
