"""The lab-test configuration: a typed, validated `LabConfig` read from TOML.

The TOML schema is the one the CLI has always read ([test], [mesh], [material],
[solver], [output]); each section is a frozen dataclass whose fields carry their default,
their unit and their check, so the schema below is derived from the dataclasses and an
editor can follow `cfg.test.platen_velocity`. An unknown key, a missing required key or a
value out of range is a ConfigError naming `section.key`.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
from dataclasses import dataclass, field, fields

from ..config import REQUIRED, apply_overrides, bool_check, check_sections, choice, integer, number, read_toml, string
from ..errors import ConfigError
from ..materials import Material

TEST_KINDS = ("ucs", "bd", "biaxial")
#: how a Brazilian disc is loaded (test.bd_loading): flat rigid platens; the ISRM (1978) curved
#: jaws, whose radius is 1.5 times the disc's; flat platens with a soft cushion strip on each side
BD_LOADINGS = ("flat", "jaws", "cushion")
#: ISRM suggested method: the jaws' radius of curvature over the disc's radius
ISRM_JAW_RADIUS_RATIO = 1.5
#: BD cushion strips (test.cushion_thickness / cushion_width = 0): fractions of D; their Poisson's ratio
CUSHION_THICKNESS, CUSHION_WIDTH, CUSHION_POISSON = 0.04, 0.2, 0.3
#: test.loading: the platen speed programmes (warpfdem.lab.loading)
LOADINGS = ("constant", "two_speed")

#: material.damping of a lab test unless given: the element viscous stress (beta) that keeps
#: the tests quasi-static over E 10-80 GPa, 20-100 mm, h 0.5-4 mm (studies/quasi_static);
#: with the engine's default 0 a specimen rings and its peak depends on the platen speed
LAB_DAMPING = 0.1

#: an automatic platen speed (test.platen_velocity = 0) gives the estimated time to the
#: peak at least this many P-wave transit times of the specimen (spec section 6). A disc
#: needs more: at 60 transits halving the speed lowered a 100 mm BD's bts by 2.04 %
#: (studies/loading_rate), the UCS peaks by 0.07-0.15 % at 130 transits
QUASI_STATIC_TRANSITS = {"ucs": 60.0, "biaxial": 60.0, "bd": 120.0}
#: and is never faster than this [m/s] (each platen), the examples' speed
MAX_AUTO_VELOCITY = 0.1


def _f(default, check=None, unit="", doc=""):
    return field(default=default, metadata=dict(check=check, unit=unit, doc=doc))


def _req(check, unit="", doc=""):
    return field(default=REQUIRED, metadata=dict(check=check, unit=unit, doc=doc))


@dataclass(frozen=True)
class TestSpec:
    """[test]: the laboratory test and its loading."""

    kind: str = _req(choice(*TEST_KINDS), doc="ucs | bd | biaxial")
    width: float = _f(0.05, number(0, lo_open=True), "m", "UCS / biaxial specimen width W")
    height: float = _f(0.1, number(0, lo_open=True), "m", "UCS / biaxial specimen height H")
    diameter: float = _f(0.05, number(0, lo_open=True), "m", "BD disc diameter D")
    platen_velocity: float = _f(0.0, number(0), "m/s", "speed of each platen; 0 = automatic (quasi-static)")
    loading: str = _f("constant", choice(*LOADINGS), "",
                      "platen speed programme: constant | two_speed (fast elastic stage, then platen_velocity)")
    fast_factor: float = _f(4.0, number(1), "", "two_speed: the elastic stage's speed, x platen_velocity")
    quasi_static_from: float = _f(0.7, number(0, 1, hi_open=True), "",
                                  "two_speed: at platen_velocity from this x the estimated peak strain on "
                                  "(or from the first cracking)")
    platen_friction_deg: float = _f(0.0, number(0, 90, hi_open=True), "deg", "platen-specimen friction")
    confining_pressure: float = _f(0.0, number(0), "Pa", "biaxial sigma_3")
    stop_after_peak: float = _f(0.7, number(0, 1, hi_open=True), "", "stop when stress < this x peak, after the peak")
    stop_past_peak_strain: float = _f(0.0, number(0), "",
                                      "also stop, joints broken, once the axial strain is (1 + this) x the "
                                      "peak's: a confined specimen's residual plateau (0 = off)")
    stop_above_stress: float = _f(0.0, number(0), "Pa",
                                  "also stop once the axial stress exceeds this (0 = off): a censored test, "
                                  "its peak a lower bound")
    max_axial_strain: float = _f(0.02, number(0, 1, lo_open=True), "", "stop at this axial strain")
    ramp_time: float = _f(0.0, number(0), "s", "platen velocity ramp; 0 = 5 P-wave transit times")
    confining_time: float = _f(0.0, number(0), "s", "confinement ramp (and as long a hold); 0 = automatic")
    bd_loading: str = _f("flat", choice(*BD_LOADINGS), "", "BD: flat platens | jaws (ISRM curved jaws) | "
                         "cushion (flat platens on cushion strips)")
    jaw_radius: float = _f(0.0, number(0), "m", "BD jaws' radius of curvature; 0 = 1.5 D/2 (ISRM)")
    cushion_thickness: float = _f(0.0, number(0), "m", "BD cushion strip thickness; 0 = 0.04 D")
    cushion_width: float = _f(0.0, number(0), "m", "BD cushion strip width; 0 = 0.2 D")
    cushion_youngs_modulus: float = _f(1e9, number(0, lo_open=True), "Pa",
                                       "BD cushion strip Young's modulus (cardboard / plywood: ~0.5-3 GPa)")


@dataclass(frozen=True)
class MeshSpec:
    """[mesh]: the specimen mesh."""

    element_size: float = _req(number(0, lo_open=True), "m", "target element size h")
    seed: int = _f(0, integer(0), "", "gmsh's random seed (mesh realisation)")
    file: str = _f("", string, "", "a user mesh (any format meshio reads); physical groups -> materials")


@dataclass(frozen=True)
class SolverSpec:
    """[solver]: device, precision and the step loop."""

    device: str = _f("auto", string, "", "auto | cpu | cuda[:N]")
    precision: str = _f("float32", choice("float32", "float64"))
    plane: str = _f("strain", choice("strain", "stress"))
    time_step: float = _f(0.0, number(0), "s", "0 = automatic")
    time_step_safety: float = _f(0.8, number(0, 1, lo_open=True))
    nodal_damping: float = _f(0.0, number(0), "1/s", "mass-proportional damping alpha")
    graph_steps: int = _f(50, integer(1), "", "steps per captured CUDA graph")
    max_steps: int = _f(5_000_000, integer(1), "", "the run stops (incomplete) after this many steps")
    deterministic: bool = _f(False, bool_check, "", "bit-identical reruns on CUDA (fixed-order sums; slower)")
    profile: bool = _f(False, bool_check, "", "wait for the device after each phase (phase_seconds)")
    contact_breakage_chunks: int = _f(1, integer(1), "chunks", "chunks a breakage may wait for its triangles to "
                                      "join the contact (1 = the next; N: one re-detection for N chunks' breaks)")


@dataclass(frozen=True)
class OutputSpec:
    """[output]: what a run writes."""

    dir: str = _f("", string, "", "run directory; '' = runs/<kind>")
    snapshots: int = _f(20, integer(0), "", "periodic field snapshots over the run")
    event_snapshots: int = _f(100, integer(0), "", "extra snapshots taken as joints break (at most)")
    history_points: int = _f(400, integer(10), "", "history rows up to the peak (about); refined near it")
    pictures: bool = _f(True, bool_check)
    progress: bool = _f(True, bool_check)
    checkpoint_every: int = _f(50, integer(0), "", "history rows between checkpoints; 0 = none")


SECTIONS = dict(test=TestSpec, mesh=MeshSpec, solver=SolverSpec, output=OutputSpec)


#: informational [material] keys (not Material's): the element size a calibrated material was calibrated
#: at (`warpfdem calibrate` writes it; a run at another mesh.element_size warns); 0 = not calibrated
MATERIAL_INFO_KEYS = ("calibrated_element_size",)


def _material_defaults() -> dict:
    out = {f.name: f.default for f in fields(Material)}
    out["damping"] = LAB_DAMPING
    out["calibrated_element_size"] = 0.0
    return out


def _schema_of(cls) -> dict:
    return {f.name: (f.default, f.metadata["check"]) for f in fields(cls)}


#: section -> key -> (default, check), derived from the dataclasses; [material] is checked by Material
SCHEMA = {
    "test": _schema_of(TestSpec),
    "mesh": _schema_of(MeshSpec),
    "material": {k: (v, None) for k, v in _material_defaults().items()},
    "solver": _schema_of(SolverSpec),
    "output": _schema_of(OutputSpec),
}

#: keys that do not change a run's result: a resumed run may change them
RESULT_NEUTRAL_KEYS = {("solver", "device"), ("solver", "profile"), ("solver", "max_steps"), ("output", "dir"),
                       ("output", "pictures"), ("output", "progress"), ("output", "checkpoint_every"),
                       ("material", "calibrated_element_size")}
#: result-affecting keys added later, with the default that gives the results from before them
LATER_KEYS = {("solver", "contact_breakage_chunks"): 1, ("test", "stop_past_peak_strain"): 0.0,
              ("test", "stop_above_stress"): 0.0}


@dataclass(frozen=True)
class LabConfig:
    """A validated lab-test configuration. Units SI (see each field's metadata["unit"])."""

    test: TestSpec
    mesh: MeshSpec
    material: Material
    solver: SolverSpec
    output: OutputSpec
    calibrated_element_size: float = 0.0  # [m] material.calibrated_element_size (informational)

    @property
    def kind(self) -> str:
        return self.test.kind

    def to_dict(self) -> dict:
        """The TOML tables of this config ({section: {key: value}}), every default filled."""
        out = {name: dataclasses.asdict(getattr(self, name)) for name in SCHEMA}
        out["material"]["calibrated_element_size"] = self.calibrated_element_size
        return out

    def replace(self, **changes) -> "LabConfig":
        """A validated copy with "section.key" changes, e.g. replace(**{"test.platen_velocity": 0.05})."""
        data = self.to_dict()
        for dotted, value in changes.items():
            section, key = dotted.split(".", 1)
            data[section][key] = value
        return validate(data)

    def result_keys(self) -> dict:
        """The {"section.key": value} that determine the result (what a resume must not change).

        A key added after results were cached (LATER_KEYS) counts only when set to other than its
        default, which reproduces the results from before it: earlier caches and checkpoints stay valid."""
        return {f"{s}.{k}": v for s, sec in self.to_dict().items() for k, v in sec.items()
                if (s, k) not in RESULT_NEUTRAL_KEYS and not ((s, k) in LATER_KEYS and v == LATER_KEYS[(s, k)])}


def load(path: str | None = None, overrides=(), data: dict | None = None) -> LabConfig:
    """Read, override ("section.key=value" strings, the CLI's --set) and validate a configuration."""
    if data is None:
        if path is None:
            raise ConfigError("no configuration given")
        data = read_toml(path, "config file")
    return validate(apply_overrides(copy.deepcopy(data), overrides))


def validate(data: dict | LabConfig) -> LabConfig:
    """A LabConfig from raw TOML tables (defaults filled, every value checked)."""
    if isinstance(data, LabConfig):
        return data
    out, errors = check_sections(data, SCHEMA)
    material, info = None, {}
    if "material" in out:
        info = {k: out["material"].pop(k) for k in MATERIAL_INFO_KEYS}
        if isinstance(info["calibrated_element_size"], bool) or not isinstance(info["calibrated_element_size"],
                                                                              (int, float)) \
                or info["calibrated_element_size"] < 0:
            errors.append(f"material.calibrated_element_size = {info['calibrated_element_size']!r}: a size >= 0 [m]")
            info = {}
        try:
            material = Material(**out["material"])
        except ConfigError as exc:
            errors += str(exc).splitlines()
        except TypeError as exc:
            errors.append(f"[material]: {exc}")
    t = out.get("test", {})
    if t.get("kind") == "biaxial" and isinstance(t.get("confining_pressure"), float) and t["confining_pressure"] <= 0:
        errors.append("test.confining_pressure must be > 0 [Pa] for a biaxial test")
    if t.get("kind") in TEST_KINDS and t.get("kind") != "bd" and t.get("bd_loading", "flat") != "flat":
        errors.append(f"test.bd_loading = {t['bd_loading']!r}: applies to a Brazilian disc (test.kind = \"bd\")")
    if (t.get("kind") == "bd" and isinstance(t.get("jaw_radius"), float) and isinstance(t.get("diameter"), float)
            and 0 < t["jaw_radius"] <= 0.5 * t["diameter"]):
        errors.append(f"test.jaw_radius = {t['jaw_radius']}: must exceed the disc's radius "
                      f"({0.5 * t['diameter']:g} m); ISRM jaws have 1.5 times it (0 = that)")
    mesh_file = out.get("mesh", {}).get("file")
    if isinstance(mesh_file, str) and mesh_file and not os.path.isfile(mesh_file):
        errors.append(f"mesh.file = {mesh_file!r}: file not found")
    if errors:  # every problem at once, one line each
        raise ConfigError("\n".join(errors))
    if not out["output"]["dir"]:
        out["output"]["dir"] = os.path.join("runs", t["kind"])
    return LabConfig(test=TestSpec(**t), mesh=MeshSpec(**out["mesh"]), material=material,
                     solver=SolverSpec(**out["solver"]), output=OutputSpec(**out["output"]),
                     calibrated_element_size=float(info.get("calibrated_element_size", 0.0)))


def units(cls) -> dict:
    """{field: unit} of a section dataclass (for docs and the summary's units block)."""
    return {f.name: f.metadata.get("unit", "") for f in fields(cls)}


def estimated_peak_strain(cfg: LabConfig) -> float:
    """A rough axial strain at the peak from the strengths [-] (sizes the history and the speed).

    UCS/biaxial: (4 c + sigma_3) / E x 1.2 (the joints' compliance); BD: f_t / E x 7.5 (the
    platen gap closes far more than the centre strains). Fitted to the examples (UCS peak
    strain 3.7e-3, estimate 4.1e-3; BD 1.7e-3, estimate 1.7e-3). On cushion strips the disc's
    indentation of both strips under the peak load P = pi D f_t / 2 is added (cushion_indentation).
    """
    mat, t = cfg.material, cfg.test
    if t.kind == "bd":
        eps = mat.tensile_strength / mat.youngs_modulus * 7.5
        if t.bd_loading == "cushion":
            # the strips' plane-strain modulus E / (1 - nu^2) (plane stress: E)
            E = t.cushion_youngs_modulus / ((1.0 - CUSHION_POISSON ** 2) if cfg.solver.plane == "strain" else 1.0)
            eps += 2.0 * cushion_indentation(0.5 * math.pi * t.diameter * mat.tensile_strength, 0.5 * t.diameter,
                                             *cushion_strips(t, t.diameter), E) / t.diameter
        return eps
    return (4.0 * mat.cohesion + t.confining_pressure) / mat.youngs_modulus * 1.2


def cushion_strips(t, D: float) -> tuple[float, float]:
    """[m] (thickness, width) of the BD cushion strips of [test] t on a disc of diameter D [m]:
    test.cushion_thickness / cushion_width, or CUSHION_THICKNESS / CUSHION_WIDTH x D."""
    return t.cushion_thickness or CUSHION_THICKNESS * D, t.cushion_width or CUSHION_WIDTH * D


def cushion_indentation(P: float, R: float, thickness: float, width: float, modulus: float) -> float:
    """[m] how far a disc of radius R [m] sinks into a thin elastic strip on a rigid platen under the load
    P [N/m]: the strip as a Winkler layer (pressure = modulus / thickness x the local closure) under a
    parabolic disc, so the contact half-width a = (3 P t R / (2 E))^(1/3) and the depth a^2 / (2 R) while
    a < width / 2, and P t / (E w) + w^2 / (24 R) once the whole width is in contact (the two meet at
    a = w / 2). The disc presses in deeper than the strip compresses on average (P t / (E w)): the BD
    example on cushions at h = 1 mm (seed 2, CPU) peaked at an axial strain of 1.075e-2; with the mean
    compression the estimate was 5.5e-3, with the indentation 9.8e-3 (studies/bd_loading)."""
    a = (1.5 * P * thickness * R / modulus) ** (1.0 / 3.0)
    if a <= 0.5 * width:
        return a * a / (2.0 * R)
    return P * thickness / (modulus * width) + width * width / (24.0 * R)


def loaded_height(cfg: LabConfig) -> float:
    """[m] the specimen's extent along the loading axis (H, or D for a disc)."""
    return cfg.test.diameter if cfg.test.kind == "bd" else cfg.test.height


def platen_velocity(cfg: LabConfig) -> float:
    """[m/s] the speed of each platen: test.platen_velocity, or (0) the automatic quasi-static one.

    Automatic: the gap closes at 2 v, so the estimated peak strain is reached after
    eps H / (2 v); v is chosen so that this is QUASI_STATIC_TRANSITS P-wave transit times
    H / c_p (H cancels), and at most MAX_AUTO_VELOCITY.
    """
    if cfg.test.platen_velocity > 0:
        return cfg.test.platen_velocity
    c_p = math.sqrt(cfg.material.p_wave_modulus(cfg.solver.plane) / cfg.material.density)
    n = QUASI_STATIC_TRANSITS[cfg.test.kind]
    return min(MAX_AUTO_VELOCITY, estimated_peak_strain(cfg) * c_p / (2.0 * n))
