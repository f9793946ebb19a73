"""Laboratory tests: uniaxial compression (UCS), Brazilian disc (BD) and biaxial compression.

Spec section 6. A driver builds the scene (specimen + two rigid platens, confinement),
runs it to the post-peak drop, measures what a laboratory reports and writes the run
directory: summary.json, history.csv, run.h5 (+ run.xdmf), stress_strain.png,
fracture.png.

Conventions: compression positive for axial stress and strain; lateral strain positive
in expansion. Each platen moves towards the specimen at `platen_velocity` after a
smooth ramp (the gap closes at twice that). Axial stress = mean platen reaction / W
(BD: the platen force P per unit thickness); axial strain = change of the platen gap /
H; lateral strain from the lateral boundaries at mid-height.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import checkpoint
from . import mesh as meshmod
from . import render
from .io import RunWriter, read_run, write_history_csv
from .errors import BlowUpError, ConfigError
from .materials import Material
from .model import ModelBuilder
from .solver import Solver

BODY_SPECIMEN = 0
BODY_BOTTOM = 1
BODY_TOP = 2

#: history rows reach run.h5 in batches at least this often [s] (and before every checkpoint)
HISTORY_FLUSH_SECONDS = 2.0
CHECKPOINT_FILE = "checkpoint.npz"  # in the run directory, every output.checkpoint_every intervals
CONFIG_FILE = "config.json"  # the validated config, saved at the start (what --resume DIR runs)


@dataclass
class Scene:
    """A built lab-test scene and the node sets its measurements use.

    In a batch (warpfdem.batch) several scenes share one model: `bodies` are then this
    specimen's (specimen, bottom platen, top platen) body ids and `joints` the indices of
    its joints; a single run has the defaults (bodies 0, 1, 2; every joint).
    """

    kind: str
    model: object
    width: float  # [m] loaded width (UCS/biaxial W; BD: D)
    height: float  # [m] gauge height (UCS/biaxial H; BD: D)
    top_nodes: np.ndarray
    bottom_nodes: np.ndarray
    left_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    right_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    load_start: float = 0.0  # [s] platens start moving
    ramp: float = 0.0  # [s]
    bodies: tuple = (BODY_SPECIMEN, BODY_BOTTOM, BODY_TOP)
    joints: np.ndarray | None = None  # this specimen's joint indices; None = all of the model's
    center_x: float = 0.0  # [m] x of the specimen's centre (BD: the loaded diameter)


@dataclass
class SpecimenParts:
    """What add_specimen put into a ModelBuilder: body ids, extent and timing of one specimen."""

    kind: str
    bodies: tuple  # (specimen, bottom platen, top platen)
    xmin: float
    xmax: float
    ymin: float
    ymax: float
    load_start: float
    ramp: float

    @property
    def width(self):
        return self.xmax - self.xmin

    @property
    def height(self):
        return self.ymax - self.ymin


def _platen(x0, x1, y0, thickness, h):
    nx = max(2, int(math.ceil((x1 - x0) / h - 1e-9)))  # not one more for a specimen shifted by round-off
    return meshmod.structured_rectangle(x1 - x0, thickness, nx, 1, origin=(x0, y0), pattern="alternating")


def specimen_mesh(cfg: dict):
    """The specimen's TriMesh of a validated configuration (mesh.file, or generated with gmsh)."""
    t, mc = cfg["test"], cfg["mesh"]
    h = mc["element_size"]
    if mc["file"]:
        specimen = meshmod.load(mc["file"])
    elif t["kind"] == "bd":
        specimen = meshmod.disc(t["diameter"], h, seed=mc["seed"], center=(0.0, 0.0))
    else:
        specimen = meshmod.rectangle(t["width"], t["height"], h, seed=mc["seed"])
    n_el = len(specimen.triangles)
    if n_el > 2_000_000:
        raise ConfigError(f"mesh.element_size = {h}: {n_el} triangles is more than this driver allows (2e6)")
    return specimen


def platen_margin(width: float) -> float:
    """How far [m] each platen reaches beyond the specimen on either side."""
    return 0.1 * width


def add_specimen(b: ModelBuilder, cfg: dict, specimen) -> SpecimenParts:
    """Add one specimen (its materials, two rigid platens, load programmes, confinement) to b."""
    t, sc = cfg["test"], cfg["solver"]
    mat: Material = cfg["material_obj"]
    kind = t["kind"]
    h = cfg["mesh"]["element_size"]
    P = specimen.points
    xmin, xmax = P[:, 0].min(), P[:, 0].max()
    ymin, ymax = P[:, 1].min(), P[:, 1].max()
    W, H = xmax - xmin, ymax - ymin

    n_mat = int(specimen.material.max()) + 1 if len(specimen.material) else 1
    spec_mat = b.add_material(mat)
    mats = [spec_mat] + [b.add_material(mat) for _ in range(n_mat - 1)]
    platen_mat = b.add_material(replace(mat, fracture_friction_deg=t["platen_friction_deg"]))

    c_p = math.sqrt(mat.p_wave_modulus(sc["plane"]) / mat.density)
    transit = H / c_p
    ramp = t["ramp_time"] if t["ramp_time"] > 0 else 5.0 * transit
    load_start = 0.0
    if kind == "biaxial":
        t_conf = t["confining_time"] if t["confining_time"] > 0 else 10.0 * transit
        conf = b.add_program(0.0, t_conf)
        load_start = 2.0 * t_conf  # ramp, then hold as long
    prog = b.add_program(load_start, ramp)

    body = b.add_body(specimen, mats)
    thick = max(2.0 * h, 0.04 * W)
    margin = platen_margin(W)
    v = t["platen_velocity"]
    bottom = b.add_body(_platen(xmin - margin, xmax + margin, ymin - thick, thick, h), platen_mat,
                        rigid=True, velocity=(0.0, v), program=prog)
    top = b.add_body(_platen(xmin - margin, xmax + margin, ymax, thick, h), platen_mat,
                     rigid=True, velocity=(0.0, -v), program=prog)
    if kind == "biaxial":
        eps = 1e-6 * W
        lateral = lambda M: (M[:, 0] < xmin + eps) | (M[:, 0] > xmax - eps)  # noqa: E731
        b.add_edge_pressure(lateral, t["confining_pressure"], program=conf, body=body)
    return SpecimenParts(kind, (body, bottom, top), xmin, xmax, ymin, ymax, load_start, ramp)


def scene_of(model, parts: SpecimenParts) -> Scene:
    """The Scene (node and joint sets) of one specimen of a finalized model."""
    X = model.host["X"]
    body = model.host["origin"][:, 0]
    spec, bottom, top = parts.bodies
    W, H = parts.width, parts.height
    scene = Scene(parts.kind, model, W, H, np.nonzero(body == top)[0], np.nonzero(body == bottom)[0],
                  load_start=parts.load_start, ramp=parts.ramp, bodies=parts.bodies,
                  center_x=0.5 * (parts.xmin + parts.xmax))
    jn = model.host["joint_nodes"]
    if len(jn) and (body[jn[:, 0]] != spec).any():  # other bodies have joints: keep this one's
        scene.joints = np.nonzero(body[jn[:, 0]] == spec)[0]
    if parts.kind != "bd":
        eps = 1e-6 * W
        band = (body == spec) & (np.abs(X[:, 1] - (parts.ymin + 0.5 * H)) <= 0.1 * H)
        scene.left_nodes = np.nonzero(band & (X[:, 0] < parts.xmin + eps))[0]
        scene.right_nodes = np.nonzero(band & (X[:, 0] > parts.xmax - eps))[0]
    return scene


def build_scene(cfg: dict, device=None) -> Scene:
    """Specimen and platens for cfg["test"]["kind"] from a validated configuration."""
    sc = cfg["solver"]
    b = ModelBuilder(plane=sc["plane"])
    parts = add_specimen(b, cfg, specimen_mesh(cfg))
    dev = None if sc["device"] == "auto" else sc["device"]
    model = b.finalize(dev if device is None else device, sc["precision"])
    return scene_of(model, parts)


#: below this coefficient of determination the elastic window is reported as noisy
ELASTIC_FIT_MIN_R2 = 0.98


def make_solver(cfg: dict, model) -> Solver:
    """The Solver of a lab test's model (one specimen, or a batch of them) from the validated
    config's solver table (contact on: platens, fragments)."""
    sc = cfg["solver"]
    return Solver(model, time_step=sc["time_step"], safety=sc["time_step_safety"],
                  nodal_damping=sc["nodal_damping"], graph_steps=sc["graph_steps"], contact=True,
                  deterministic=sc["deterministic"], profile=sc["profile"])


def window_fit(x, y, peak_index, lo=0.4, hi=0.6, ref=None):
    """(slope, R^2) of the least-squares line of y against x over the pre-peak samples where
    ref is lo..hi of its peak; (nan, nan) with fewer than 3 samples there."""
    ref = y if ref is None else ref
    r, xs, ys = ref[: peak_index + 1], x[: peak_index + 1], y[: peak_index + 1]
    sel = (r >= lo * ref[peak_index]) & (r <= hi * ref[peak_index])
    if sel.sum() < 3:
        return float("nan"), float("nan")
    slope, icpt = np.polyfit(xs[sel], ys[sel], 1)
    res = ys[sel] - (slope * xs[sel] + icpt)
    tot = ys[sel] - ys[sel].mean()
    r2 = 1.0 - float(res @ res) / float(tot @ tot) if float(tot @ tot) > 0 else float("nan")
    return float(slope), r2


def window_slope(x, y, peak_index, lo=0.4, hi=0.6, ref=None):
    """Least-squares slope of y against x over the pre-peak samples where ref is lo..hi of its peak."""
    return window_fit(x, y, peak_index, lo, hi, ref)[0]


def crack_length(model, joint_state, joints=None) -> float:
    """Total reference length of the broken joints [m] (of the joint indices `joints`; None = all)."""
    jn = model.host["joint_nodes"]
    if len(jn) == 0:
        return 0.0
    X = model.host["X"]
    js = np.asarray(joint_state)[: len(jn)]
    if joints is not None:
        jn, js = jn[joints], js[joints]
    broken = js != 0
    return float(np.linalg.norm(X[jn[broken, 1]] - X[jn[broken, 0]], axis=1).sum())


def read_host(state) -> dict:
    """The arrays the measurements read (u, reaction, joint_state), copied to the host once."""
    return dict(u=state.u.numpy(), reaction=state.reaction.numpy(),
                joint_state=state.joint_state.numpy()[: state.model.n_joints])


def specimen_joint_state(scene: Scene, joint_state) -> np.ndarray:
    """The joint states (0 intact, 1 Mode I, 2 Mode II, 3 mixed) of the scene's specimen."""
    js = np.asarray(joint_state)[: scene.model.n_joints]
    return js if scene.joints is None else js[scene.joints]


def fracture_counts(js) -> dict:
    return dict(total=int((js > 0).sum()), mode1=int((js == 1).sum()), mode2=int((js == 2).sum()),
                mixed=int((js == 3).sum()))


def fracture_patterns(X, joint_nodes, joint_state, kind: str, diameter: float | None = None,
                      center_x: float = 0.0, bins_deg: float = 15.0) -> dict:
    """Fracture-pattern measures of one specimen's joints (reference coordinates X [m]).

    All tests: mode shares (mode I / mode II / mixed of the broken joints) and the
    histogram of the broken joints' orientation, measured from the loading (vertical) axis
    in degrees, 0 (axial) to 90 (horizontal). BD: central_share = share of the broken
    joints whose midpoint lies within |x - center_x| < 0.15 D of the loaded diameter.
    """
    js = np.asarray(joint_state)[: len(joint_nodes)]
    broken = js > 0
    n = int(broken.sum())
    out = dict(broken=n)
    for name, code in (("mode1", 1), ("mode2", 2), ("mixed", 3)):
        out[f"{name}_share"] = float((js == code).sum() / n) if n else float("nan")
    a, b = X[joint_nodes[broken, 0]], X[joint_nodes[broken, 1]]
    d = b - a
    ang = np.degrees(np.arctan2(np.abs(d[:, 0]), np.abs(d[:, 1])))
    edges = np.arange(0.0, 90.0 + 1e-9, bins_deg)
    hist, _ = np.histogram(ang, bins=edges)
    out["orientation_bins_deg"] = edges.tolist()
    out["orientation_counts"] = hist.astype(int).tolist()
    if kind == "bd":
        mid = 0.5 * (a + b)
        D = diameter if diameter else float(X[:, 0].max() - X[:, 0].min())
        out["central_share"] = float((np.abs(mid[:, 0] - center_x) < 0.15 * D).mean()) if n else 0.0
    return out


ENERGY_COLUMNS = ("kinetic", "elastic", "joint_elastic", "fracture", "damping", "friction", "contact_elastic",
                  "external_work", "balance_error")


def measure(scene: Scene, solver: Solver, state, host: dict | None = None, energies: bool = True) -> dict:
    """One row of the history: stresses, strains, fracture counts, energies (host reads).

    host: the arrays of read_host(state), when the caller measures several specimens of one
    model at once; energies=False leaves out the (whole-model) energy columns.
    """
    host = host or read_host(state)
    u, R = host["u"], host["reaction"]
    force_top = -float(R[scene.top_nodes, 1].sum())  # the specimen pushes the top platen up
    force_bottom = float(R[scene.bottom_nodes, 1].sum())
    force = 0.5 * (force_top + force_bottom)  # [N/m]
    gap_change = float(u[scene.top_nodes[0], 1] - u[scene.bottom_nodes[0], 1])
    row = dict(step=state.step, time=state.time, platen_force=force,
               platen_displacement=-gap_change, axial_strain=-gap_change / scene.height,
               axial_stress=force / scene.width)
    if scene.kind == "bd":
        row["tensile_stress"] = 2.0 * force / (math.pi * scene.width)  # at the disc centre (Hondros)
    if len(scene.left_nodes) and len(scene.right_nodes):
        row["lateral_strain"] = float(u[scene.right_nodes, 0].mean() - u[scene.left_nodes, 0].mean()) / scene.width
    counts = fracture_counts(specimen_joint_state(scene, host["joint_state"]))
    row.update(broken=counts["total"], mode1=counts["mode1"], mode2=counts["mode2"], mixed=counts["mixed"])
    if energies:
        e = solver.latest_energies(state)
        for k in ENERGY_COLUMNS:
            row[k] = e[k]
    return row


def sampling_interval(cfg: dict, scene: Scene, dt: float, graph_steps: int) -> tuple[float, int]:
    """(estimated steps to about the peak, history interval in steps).

    About output.history_points rows up to a peak estimated from the strengths; the
    interval is a multiple of graph_steps (whole captured graphs between reads).
    """
    mat, t = cfg["material_obj"], cfg["test"]
    bd = t["kind"] == "bd"
    strength = mat.tensile_strength if bd else 4.0 * mat.cohesion + t["confining_pressure"]
    strain_est = strength / mat.youngs_modulus * (3.0 if bd else 1.5)
    time_est = scene.load_start + scene.ramp + strain_est * scene.height / (2.0 * t["platen_velocity"])
    steps_est = time_est / dt
    per_row = int(round(steps_est / cfg["output"]["history_points"] / graph_steps))
    return steps_est, max(graph_steps, per_row * graph_steps)


def stop_reason(scene: Scene, test: dict, row: dict, peak: float) -> str | None:
    """Why the test ends at this row ("complete": past the post-peak drop; or the strain limit), else None."""
    after_peak = row["time"] > scene.load_start + scene.ramp and peak > 0 and row["broken"] > 0
    if after_peak and row["axial_stress"] < test["stop_after_peak"] * peak:
        return "complete"
    if row["axial_strain"] > test["max_axial_strain"]:
        return "complete: strain limit"
    return None


def postprocess(kind: str, rows: list[dict], scene: Scene, material: Material, plane: str) -> dict:
    """E, nu (3-D and apparent), peak strength, BD tensile strength from the history."""
    s = np.array([r["axial_stress"] for r in rows])
    e = np.array([r["axial_strain"] for r in rows])
    k = int(np.argmax(s)) if len(s) else 0
    out = dict(peak_stress=float(s[k]) if len(s) else float("nan"), peak_strain=float(e[k]) if len(s) else float("nan"))
    E_app = nu_app = r2 = float("nan")
    if kind != "bd" and len(s) > 3:
        E_app, r2 = window_fit(e, s, k)
        out["elastic_fit_r2"] = r2
        if r2 < ELASTIC_FIT_MIN_R2:  # nan (too few samples) compares False: no warning for that
            out["warnings"] = [
                f"youngs_modulus: the stress-strain curve is not straight over 40-60 % of the peak "
                f"(R^2 = {r2:.3f} < {ELASTIC_FIT_MIN_R2}): the specimen rings or yields early; E and nu "
                f"from this window are unreliable (more damping, a slower platen or more history points)"]
        if "lateral_strain" in rows[0]:
            lat = np.array([r["lateral_strain"] for r in rows])
            nu_app = window_slope(e, lat, k, ref=s)
    if plane == "strain":
        nu3 = nu_app / (1.0 + nu_app)
        E3 = E_app * (1.0 - nu3 ** 2)
    else:
        nu3, E3 = nu_app, E_app
    out.update(youngs_modulus=E3, poisson_ratio=nu3, apparent_youngs_modulus=E_app, apparent_poisson_ratio=nu_app)
    if kind == "bd":
        P = max(r["platen_force"] for r in rows) if rows else float("nan")
        out["tensile_strength"] = 2.0 * P / (math.pi * scene.width)
        out["peak_force"] = P
    return out


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    return x


def write_summary(path, summary):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(_json_safe(summary), f, indent=2)
    os.replace(tmp, path)


def save_config(out_dir, cfg) -> str:
    """Write the validated config to out_dir/config.json (atomically); returns the path."""
    path = os.path.join(out_dir, CONFIG_FILE)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(_json_safe(_config_for_summary(cfg)), f, indent=2)
    os.replace(tmp, path)
    return path


def saved_config(out_dir) -> dict:
    """The config a run directory was started with (its config.json), not yet validated."""
    path = os.path.join(out_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise ConfigError(f"--resume {out_dir}: no {CONFIG_FILE} there (not a warpfdem run directory?)")
    with open(path) as f:
        return json.load(f)


#: config keys a resumed run may change (they do not change the result)
RESUME_MAY_CHANGE = {("solver", "device"), ("output", "dir"), ("output", "pictures"), ("output", "progress"),
                     ("output", "checkpoint_every")}


def _check_resumed_config(out_dir, cfg):
    from . import config as configmod

    saved = configmod.validate(saved_config(out_dir))
    for sec, keys in configmod.SCHEMA.items():
        for key in keys:
            if (sec, key) not in RESUME_MAY_CHANGE and saved[sec][key] != cfg[sec][key]:
                raise ConfigError(f"--resume {out_dir}: {sec}.{key} = {cfg[sec][key]!r} differs from the run's "
                                  f"{saved[sec][key]!r}")


def run_test(cfg: dict, out_dir: str | None = None, device=None, resume: bool = False,
             interval: int | None = None) -> dict:
    """Run the laboratory test of a validated configuration; returns the summary.

    interval: steps between history rows (None: about output.history_points rows to the
    peak, sampling_interval); a batch (warpfdem.batch) and its single-run check share one.

    Every output.checkpoint_every intervals the full state goes to out_dir/checkpoint.npz
    (warpfdem.checkpoint). resume=True continues the run in out_dir from its checkpoint
    (run.h5 cut back to the checkpoint's rows and snapshots, then appended to) with the
    result of a run never interrupted: bit-identical on the CPU.
    """
    t0 = time.perf_counter()
    out_dir = out_dir or cfg["output"]["dir"]
    os.makedirs(out_dir, exist_ok=True)
    kind = cfg["test"]["kind"]
    scene = build_scene(cfg, device)
    model = scene.model
    sc = cfg["solver"]
    solver = make_solver(cfg, model)
    state = model.state()
    ckpt_path = os.path.join(out_dir, CHECKPOINT_FILE)
    resumed = None
    if resume:
        if not os.path.isfile(ckpt_path):
            raise ConfigError(f"--resume {out_dir}: no {CHECKPOINT_FILE} there (killed before its first "
                              "checkpoint, or output.checkpoint_every = 0): run it again from the start")
        _check_resumed_config(out_dir, cfg)
        resumed = checkpoint.load(ckpt_path, solver, state)
        t0 -= resumed["wall_seconds"]
    ckpt_every = cfg["output"]["checkpoint_every"]
    mat = cfg["material_obj"]
    steps_est, auto_interval = sampling_interval(cfg, scene, solver.dt, solver.graph_steps)
    interval = interval or auto_interval
    n_snap = cfg["output"]["snapshots"]
    summary_base = dict(test=kind, confining_pressure=cfg["test"]["confining_pressure"],
                        time_step=solver.dt, triangles=model.n_triangles, joints=model.n_joints,
                        device=str(model.device), precision=model.precision, config=_config_for_summary(cfg))
    if resumed is None:
        writer = RunWriter(os.path.join(out_dir, "run.h5"), model, summary_base, flush_seconds=HISTORY_FLUSH_SECONDS)
        save_config(out_dir, cfg)
        if os.path.exists(ckpt_path):  # an earlier run's: it does not belong to this run.h5
            os.unlink(ckpt_path)
    else:
        summary_base["resumed_at_steps"] = resumed["resumed_at_steps"] + [resumed["step"]]
        writer = RunWriter(os.path.join(out_dir, "run.h5"), model, summary_base, append=True,
                           keep_history=resumed["n_history"], keep_snapshots=resumed["n_snapshots"],
                           flush_seconds=HISTORY_FLUSH_SECONDS)
    summary_path = os.path.join(out_dir, "summary.json")
    # until the run ends, summary.json says it is incomplete (a killed run leaves it so)
    write_summary(summary_path, dict(summary_base, status="incomplete"))
    rows = list(resumed["rows"]) if resumed else []
    peak = [max([0.0] + [r["axial_stress"] for r in rows])]
    status = "incomplete"
    progress = cfg["output"]["progress"]
    # on a terminal the line is redrawn every interval; in a log, about 20 lines per run
    progress_every = 1 if sys.stderr.isatty() else max(1, cfg["output"]["history_points"] // 20)
    tcfg = cfg["test"]
    snap_every = max(1, int(math.ceil(2.0 * steps_est / interval / max(n_snap, 1)))) if n_snap else 0

    def on_interval(st):
        nonlocal status
        row = measure(scene, solver, st)
        rows.append(row)
        writer.append_history(row)
        if snap_every and (len(rows) % snap_every == 0):
            writer.write_state(st, solver)
        peak[0] = max(peak[0], row["axial_stress"])
        if progress and len(rows) % progress_every == 0:
            el = time.perf_counter() - t0
            frac = min(1.0, st.step / max(steps_est * 2, 1))
            eta = el * (1 - frac) / max(frac, 1e-9)
            shown = row["tensile_stress"] if kind == "bd" else row["axial_stress"]
            sys.stderr.write(f"\r{kind}: step {st.step:>9d}  t {st.time:.3e} s  stress {shown / 1e6:8.3f} MPa"
                             f"  broken {row['broken']:>6d}  ETA ~{eta:5.0f} s ")
            sys.stderr.flush()
        reason = stop_reason(scene, tcfg, row, peak[0])
        if reason:
            status = reason
            return False
        if ckpt_every and len(rows) % ckpt_every == 0:
            writer.flush_history()  # the checkpoint's n_history rows must be in the file
            checkpoint.save(ckpt_path, solver, st, dict(
                rows=rows, n_history=writer.n_history, n_snapshots=writer.n_snapshots, step=st.step,
                wall_seconds=time.perf_counter() - t0, resumed_at_steps=summary_base.get("resumed_at_steps", [])))
        return True

    try:
        solver.run(state, sc["max_steps"] - state.step, interval=interval, callback=on_interval)
        if status == "incomplete":
            status = "complete: step limit"
    except BlowUpError as err:
        status = f"stopped: {err}"
    finally:
        if progress:
            sys.stderr.write("\n")
    writer.write_state(state, solver)
    js = specimen_joint_state(scene, state.joint_state.numpy())
    summary = dict(summary_base)
    summary.update(postprocess(kind, rows, scene, mat, sc["plane"]))
    last = rows[-1] if rows else {}
    summary.update(
        status=status,
        broken_joints=fracture_counts(js),
        crack_length=crack_length(model, js), steps=state.step, simulated_time=state.time,
        energy_balance_error=last.get("balance_error", float("nan")), wall_seconds=time.perf_counter() - t0,
        phase_seconds=dict(solver.phase_seconds, profiled=solver.profile),
        loop_counters=dict(solver.counters, detections=getattr(solver.contact.bp, "detections", 0) if solver.contact else 0),
    )
    write_history_csv(os.path.join(out_dir, "history.csv"), rows)
    writer.close(attrs=dict(summary=_json_safe(summary)), complete=status.startswith("complete"))
    write_summary(summary_path, summary)
    if cfg["output"]["pictures"]:
        _pictures(out_dir, rows, kind)
    return summary


def _config_for_summary(cfg):
    return {k: v for k, v in cfg.items() if k != "material_obj"}


def _pictures(out_dir, rows, kind):
    hist = {k: np.array([r[k] for r in rows]) for k in rows[0]} if rows else {}
    y = "tensile_stress" if kind == "bd" else "axial_stress"
    render.stress_strain_png(hist, os.path.join(out_dir, "stress_strain.png"), y=y)
    run = read_run(os.path.join(out_dir, "run.h5"))
    render.fracture_png(run, os.path.join(out_dir, "fracture.png"))
