"""Stability study (issue 7): hard cases at the automatic time step, outcome and energy balance tabulated.

Each case runs at the automatic step (Solver's 0.8 x Gershgorin bound; no hand-tuned
dt) and either completes with a closed energy balance or stops with a clear message
(BlowUpError); none may produce NaN output. Per case the table records what it
stresses, triangles, steps, dt / dt_critical, outcome, the largest |balance error| over
the run (sampled every few hundred steps) and at the end, contact_created, NaN in the
outputs (state arrays; run.h5 and summary.json for the lab-test cases), wall time and
device.

Cases (see README.md): penalty_1000E, sliver50, nu049, platen10, shatter, spin, big.

Balance tolerance: BALANCE_TOL_CONTACT (1e-2 of the energy scale) where contact acts,
BALANCE_TOL (1e-3) without contact. The energy scale is Solver.energies' (the largest of
the initial energy, the external work and the stored energy).

Meshes: structured ones are built in numpy; the gmsh ones (UCS specimens) are read from
.gpu_meshes/stability/ (written here by `--write-meshes`, gmsh needed) so that a host
without gmsh runs the same study. Results: results/<device>-<date>.json and .md (cases
not re-run are kept from an earlier file of the same device and date).

    python studies/stability/stability.py --device cpu --quick          # CPU pass, ~minutes
    python studies/stability/stability.py --device cuda                 # full study
    python studies/stability/stability.py --write-meshes                # gmsh meshes for a GPU host
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import traceback

import numpy as np
import warp as wp

import warpfdem as wf
from warpfdem import lab
from warpfdem import mesh as meshmod
from warpfdem.device import resolve_device
from warpfdem.io import SNAPSHOT_FIELDS, read_run

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.dirname(HERE))
import benchtools  # noqa: E402

wp.config.quiet = True

MESH_DIR = os.path.join(REPO, ".gpu_meshes", "stability")
UCS_EXAMPLE = os.path.join(REPO, "examples", "ucs.toml")
BALANCE_TOL = 1e-3  # of the energy scale, no contact
BALANCE_TOL_CONTACT = 1e-2  # of the energy scale, with contact (penalty energy sampled at the half step)
SAMPLE_EVERY = 200  # steps between energy samples of the builder scenes

E, NU, RHO = 10e9, 0.25, 2500.0  # the builder scenes' rock (as in tests/)
WEAK = dict(tensile_strength=1e5, cohesion=2e5, mode1_energy=0.1, mode2_energy=0.5)  # every joint breaks


# ----------------------------------------------------------------------------- helpers

def ucs_specimen(quick):
    """(width, height, element_size) [m] of the UCS specimen (gmsh, seed 1)."""
    return (0.02, 0.04, 0.002) if quick else (0.05, 0.1, 0.0025)


def mesh_path(name):
    return os.path.join(MESH_DIR, name + ".vtu")


def ucs_mesh_file(quick):
    """The gmsh UCS specimen as a mesh file (written on first use where gmsh exists)."""
    w, h, es = ucs_specimen(quick)
    path = mesh_path(f"ucs_{w:g}x{h:g}_h{es:g}")
    if not os.path.exists(path):
        os.makedirs(MESH_DIR, exist_ok=True)
        meshmod.to_meshio(meshmod.rectangle(w, h, es, seed=1)).write(path)  # needs gmsh
    return path


def ucs_overrides(quick):
    w, h, es = ucs_specimen(quick)
    return [f"test.width={w}", f"test.height={h}", f"mesh.element_size={es}", f'mesh.file="{ucs_mesh_file(quick)}"']


def nan_report(named_arrays):
    """Names of the arrays (dict name -> array) holding a non-finite value."""
    return [k for k, a in named_arrays.items()
            if np.issubdtype(np.asarray(a).dtype, np.floating) and not np.isfinite(np.asarray(a)).all()]


def state_arrays(st):
    return {"u": st.u.numpy(), "v": st.v.numpy(), "damage": st.damage.numpy(), "reaction": st.reaction.numpy()}


def fragments(model, joint_state, triangles=None):
    """Number of fragments: connected components of the split triangles linked by intact joints."""
    jn = model.layout.joint_nodes
    intact = joint_state[: len(jn)] == 0
    root = meshmod._union_find(model.n_split, jn[intact, 0] // 3, jn[intact, 2] // 3)
    if triangles is not None:
        root = root[triangles]
    return int(len(np.unique(root)))


class Sampler:
    """Solver.run callback: energy samples (largest |balance error|, contact_created) and extra probes."""

    def __init__(self, solver, probe=None):
        self.solver, self.probe = solver, probe
        self.max_error, self.max_created, self.max_scale, self.n = 0.0, 0.0, 1e-300, 0

    def __call__(self, st):
        e = self.solver.energies(st)
        self.add(e)
        if self.probe is not None:
            self.probe(st, e)

    def add(self, e):
        self.max_error = max(self.max_error, e["balance_error"]) if np.isfinite(e["balance_error"]) else math.inf
        self.max_created = max(self.max_created, e["contact_created"])
        self.max_scale = max(self.max_scale, energy_scale(e))
        self.n += 1

    @property
    def created_rel(self):
        """Largest energy created by contact over the run / the largest energy scale of the run."""
        return self.max_created / self.max_scale


def energy_scale(e):
    """Solver.energies' scale of the balance error: initial energy, external work or stored energy [J/m]."""
    return max(abs(e["initial"]), abs(e["external_work"]), e["kinetic"] + e["elastic"] + e["joint_elastic"])


def start(model, contact):
    """(Solver at the automatic step, fresh State, Sampler) of a ModelBuilder scene."""
    sol = wf.Solver(model, contact=contact)
    return sol, model.state(), Sampler(sol)


def finish(sol, st, smp, steps, tol, sample_every=SAMPLE_EVERY):
    """Run `steps` steps, catching BlowUpError; the record of a builder case."""
    outcome = "completed"
    try:
        sol.run(st, steps, interval=sample_every, callback=smp)
    except wf.BlowUpError as err:
        outcome = f"stopped: {err}"
    e = sol.energies(st)
    smp.add(e)
    nans = nan_report(state_arrays(st)) + [k for k in ("kinetic", "elastic", "balance_error") if not np.isfinite(e[k])]
    m = sol.model
    rec = dict(triangles=m.n_triangles, joints=m.n_joints, precision=m.precision, steps=st.step, dt=sol.dt,
               dt_critical=sol.dt_critical, dt_ratio=sol.dt / sol.dt_critical, simulated_time=st.time,
               outcome=outcome, balance_error_max=smp.max_error,
               balance_error_end=e["balance_error"], balance_samples=smp.n, balance_tol=tol,
               contact_created=e["contact_created"], contact_created_rel_max=smp.created_rel,
               broken_joints=int((st.joint_state.numpy()[: m.n_joints] != 0).sum()), nan=nans,
               energies_end={k: e[k] for k in ("initial", "external_work", "kinetic", "elastic", "joint_elastic",
                                               "fracture", "damping", "friction", "contact_work")})
    return rec


def run_lab_case(overrides, device, work_dir, name, tol=BALANCE_TOL_CONTACT):
    """A UCS through warpfdem.lab.run_lab (the config is examples/ucs.toml plus `overrides`); reads back run.h5.

    outcome: "completed" unless the run stopped (BlowUpError): a test that ended at its strain
    limit or at solver.max_steps ran without blowing up (its status is kept as run_status).
    """
    out = os.path.join(work_dir, name)
    cfg = lab.load_config(UCS_EXAMPLE, overrides=list(overrides) + [
        f'output.dir="{out}"', "output.pictures=false", "output.progress=false", "output.checkpoint_every=0",
        "output.snapshots=10"])
    spec = lab.build_specimen(cfg, device)
    dt_crit = wf.Solver(spec.model, contact=True).dt_critical  # what run_lab's Solver computes
    del spec
    summary = lab.run_lab(cfg, out_dir=out, device=device)
    with open(os.path.join(out, "summary.json")) as f:
        text = f.read()
    saved = json.loads(text)
    run = read_run(os.path.join(out, "run.h5"))
    hist = run.history
    arrays = {f"history.{k}": v for k, v in hist.items()}
    for k in SNAPSHOT_FIELDS:
        arrays[f"snapshots.{k}"] = run.series(k)
    nans = nan_report(arrays)
    # summary.json writes non-finite numbers as null: list the nulls among its measurements (not the
    # keys that do not apply to a UCS and are None in any LabResult: bts, bd_crack_origin, batch, ...)
    blank = lab.LabResult(test="ucs")
    nulls = [k for k, v in saved.items() if v is None and getattr(blank, k, 0.0) is not None]
    if "NaN" in text or "Infinity" in text:
        nans.append("summary.json")
    be = np.asarray(hist.get("balance_error", [np.nan]), float)
    created = np.maximum(0.0, -np.asarray(hist.get("contact_elastic", [0.0]), float))
    scale = max(energy_scale(dict(initial=0.0, **{k: float(hist[k][i]) for k in (
        "external_work", "kinetic", "elastic", "joint_elastic")})) for i in range(len(be))) if len(be) else 1e-300
    status = summary.status
    return dict(triangles=summary.triangles, joints=summary.joints, precision=summary.precision,
                steps=summary.steps, dt=summary.time_step, dt_critical=dt_crit,
                dt_ratio=summary.time_step / dt_crit, simulated_time=summary.simulated_time,
                outcome=status if status.startswith("stopped") else "completed", run_status=status,
                balance_error_max=float(np.nanmax(be)) if np.isfinite(be).any() else math.inf,
                balance_error_end=float(be[-1]), balance_samples=int(len(be)), balance_tol=tol,
                contact_created=float(created[-1]) if len(created) else 0.0,
                contact_created_rel_max=float(created.max() / scale) if len(created) else 0.0,
                broken_joints=summary.broken_joints["total"], nan=nans, summary_nulls=nulls,
                peak_stress=summary.peak_stress, youngs_modulus=summary.youngs_modulus,
                poisson_ratio=summary.poisson_ratio)


# -------------------------------------------------------------------------------- cases

def case_penalty_1000E(device, quick, work):
    """UCS to the post-peak drop with joint and contact penalties p_f = p_n = 1000 E."""
    E_ucs = lab.load_config(UCS_EXAMPLE).material.youngs_modulus
    return run_lab_case(ucs_overrides(quick) + [f"material.fracture_penalty={1000 * E_ucs}",
                                                f"material.contact_penalty={1000 * E_ucs}"],
                        device, work, "penalty_1000E")


def case_sliver50(device, quick, work):
    """A breakable 50 x 10 mm block of aspect-50 slivers (right triangles, legs 25 x 0.5 mm) pulled apart.

    Bottom on rollers, top pulled at 1 m/s: the joints soften and break in Mode I (contact
    on for the broken faces); run to 4 x the time the peak needs.
    """
    W, H, V = 0.05, 0.01, 1.0
    blk = meshmod.structured_rectangle(W, H, 2, 20, pattern="right")
    aspect = float(meshmod.mesh_quality(blk).aspect_ratio.max())
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, tensile_strength=5e6, cohesion=20e6,
                      mode1_energy=10.0)
    b = wf.ModelBuilder()
    b.add_body(blk, b.add_material(mat))
    b.fix(lambda X: X[:, 1] < 1e-12, "y")
    b.fix(lambda X: (X[:, 1] < 1e-12) & (X[:, 0] < 1e-12), "x")
    c_p = math.sqrt(mat.p_wave_modulus() / RHO)
    ramp = 5 * H / c_p
    b.prescribe_velocity(lambda X: X[:, 1] > H - 1e-12, (0.0, V), "y", program=b.add_program(0.0, ramp))
    model = b.finalize(device, "float64")
    sol, st, smp = start(model, True)
    t_peak = ramp + mat.tensile_strength / E * H / V
    rec = finish(sol, st, smp, int(math.ceil(4 * t_peak / sol.dt)), BALANCE_TOL_CONTACT)
    rec.update(aspect_ratio=aspect, fragments=fragments(model, st.joint_state.numpy()))
    return rec


def case_nu049(device, quick, work):
    """Plane-strain UCS with nu = 0.49 (lambda = 16 E): elastic range and peak; E and nu measured back."""
    rec = run_lab_case(ucs_overrides(quick) + ["material.poisson_ratio=0.49"], device, work, "nu049")
    E_in = lab.load_config(UCS_EXAMPLE).material.youngs_modulus
    rec["input_youngs_modulus"], rec["input_poisson_ratio"] = E_in, 0.49
    return rec


def case_platen10(device, quick, work):
    """UCS with platens at 10 m/s each (100 x the example): dynamic fracture, must stay finite."""
    return run_lab_case(ucs_overrides(quick) + ["test.platen_velocity=10.0"], device, work, "platen10")


def case_shatter(device, quick, work):
    """A weak-jointed block (all joints breakable) into a rigid wall at 100 m/s: thousands of fragments."""
    n = 32 if quick else 60
    L, V = 0.01, 100.0
    blk = meshmod.structured_rectangle(L, L, n, n, origin=(-L - 0.2 * L / n, -0.5 * L), pattern="alternating")
    wall = meshmod.structured_rectangle(0.004, 0.03, 4, 30, origin=(0.0, -0.015), pattern="alternating")
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, fracture_friction_deg=30.0, **WEAK)
    b = wf.ModelBuilder()
    mid = b.add_material(mat)
    b.add_body(blk, mid, breakable=True)
    b.add_body(wall, mid, rigid=True, velocity=(0.0, 0.0))
    model = b.finalize(device, "float64")
    sol, st, smp = start(model, True)
    v = np.zeros((model.n_nodes, 2))
    v[: 3 * model.n_split, 0] = V
    st.set_velocity(v)
    ke0 = 0.5 * float((model.layout.mass * v[:, 0] ** 2).sum())
    ke_max = [0.0]
    smp.probe = lambda s, e: ke_max.__setitem__(0, max(ke_max[0], e["kinetic"] / ke0))
    c_p = math.sqrt(mat.p_wave_modulus() / RHO)
    steps = int(math.ceil(6 * L / c_p / sol.dt))  # 6 P-wave transits: every joint has broken by then
    rec = finish(sol, st, smp, steps, BALANCE_TOL_CONTACT)
    rec.update(fragments=fragments(model, st.joint_state.numpy()), impact_velocity=V, ke_max_over_ke0=ke_max[0],
               ke_end_over_ke0=rec["energies_end"]["kinetic"] / ke0)
    return rec


def case_spin(device, quick, work):
    """Large rotations: an intact jointed square and a weak-jointed plate spun at omega, > 360 deg.

    The intact square (strong joints) turns as a rigid body: an objective law keeps its
    elastic energy at the centrifugal level ~ (omega R / c_p)^2 of its kinetic energy,
    while a law that took rotation for strain would store O(1) of it after a full turn.
    The weak plate flies apart into fragments that keep spinning at omega.
    """
    omega = 2e4  # [rad/s]
    a, n_a = 0.004, 4 if quick else 8  # intact square [m], cells per side
    p, n_p = 0.008, 10 if quick else 20  # weak plate
    sq = meshmod.structured_rectangle(a, a, n_a, n_a, origin=(0.1 - a / 2, -a / 2), pattern="cross")
    plate = meshmod.structured_rectangle(p, p, n_p, n_p, origin=(-p / 2, -p / 2), pattern="alternating")
    strong = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, tensile_strength=1e9, cohesion=1e9)
    weak = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, **WEAK)
    b = wf.ModelBuilder()
    ia = b.add_body(sq, b.add_material(strong))
    b.add_body(plate, b.add_material(weak))
    model = b.finalize(device, "float64")
    X, mass = model.layout.X, model.layout.mass
    tri_body = model.layout.origin[0: 3 * model.n_split: 3, 0]
    A_tri = np.nonzero(tri_body == ia)[0]
    B_tri = np.nonzero(tri_body != ia)[0]
    A = np.zeros(model.n_nodes, bool)
    A[(3 * A_tri[:, None] + np.arange(3)).ravel()] = True
    centre = np.where(A[:, None], [0.1, 0.0], [0.0, 0.0])
    r = X - centre
    v0 = omega * np.stack([-r[:, 1], r[:, 0]], 1)  # rigid rotation about each body's centre
    sol, st, smp = start(model, True)
    st.set_velocity(v0)
    n0, n1 = 3 * np.arange(model.n_split), 3 * np.arange(model.n_split) + 1

    def orientation(x):
        d = x[n1] - x[n0]
        return np.arctan2(d[:, 1], d[:, 0])

    ang = [orientation(X)]
    el_ratio = [0.0]

    def probe(s, e):
        x = s.positions()
        ang.append(orientation(x))
        _, e_tri = sol.triangle_fields(s)
        ke_a = 0.5 * float((mass[A] * (s.v.numpy()[A] ** 2).sum(1)).sum())
        el_ratio[0] = max(el_ratio[0], float(e_tri[A_tri].sum()) / ke_a)

    smp.probe = probe
    turn = 2 * math.pi / omega
    sample = max(1, min(SAMPLE_EVERY, int(0.05 * turn / sol.dt)))  # < 0.1 rad between samples: unwrap is exact
    steps = int(math.ceil(2.0 * turn / sol.dt))  # 2 turns: contact between neighbours slows the fragments
    rec = finish(sol, st, smp, steps, BALANCE_TOL_CONTACT, sample_every=sample)
    rot = np.degrees(np.abs(np.unwrap(np.array(ang), axis=0)[-1] - ang[0]))
    c_p = math.sqrt(strong.p_wave_modulus() / RHO)
    rec.update(omega=omega, rotation_intact_deg=float(rot[A_tri].min()),
               rotation_fragments_deg_min=float(rot[B_tri].min()), rotation_fragments_deg_median=float(np.median(rot[B_tri])),
               fragments=fragments(model, st.joint_state.numpy(), B_tri),
               intact_joints_broken=int((st.joint_state.numpy()[: model.n_joints][_joints_of(model, A_tri)] != 0).sum()),
               elastic_over_kinetic_intact_max=el_ratio[0],
               centrifugal_estimate=(omega * a / math.sqrt(2) / c_p) ** 2, elastic_tol=1e-2)
    return rec


def _joints_of(model, tris):
    jn = model.layout.joint_nodes
    mask = np.zeros(model.n_split, bool)
    mask[tris] = True
    return mask[jn[:, 0] // 3]


def case_big(device, quick, work, big_size=1e6):
    """An intact breakable 1 x 1 m block of `big_size` triangles compressed from the top, a few hundred steps."""
    t0 = time.perf_counter()
    nx = int(round(math.sqrt(big_size / 2)))
    blk = meshmod.structured_rectangle(1.0, 1.0, nx, nx, pattern="alternating")
    b = wf.ModelBuilder()
    b.add_body(blk, b.add_material(wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO)))
    b.fix(lambda X: X[:, 1] < 1e-12, "y")
    b.fix(lambda X: (X[:, 1] < 1e-12) & (X[:, 0] < 1e-12), "x")
    steps = 400
    b.prescribe_velocity(lambda X: X[:, 1] > 1.0 - 1e-12, (0.0, -1.0), "y", program=b.add_program(0.0, 0.0))
    model = b.finalize(device, "float32", contact=False)
    t_build = time.perf_counter() - t0
    sol, st, smp = start(model, False)
    rec = finish(sol, st, smp, steps, BALANCE_TOL, sample_every=100)
    rec.update(build_seconds=t_build, requested_size=big_size)
    return rec


CASES = {
    "penalty_1000E": (case_penalty_1000E, "joint + contact penalties p_f = p_n = 1000 E (UCS to post-peak)"),
    "sliver50": (case_sliver50, "sliver triangles, aspect ratio 50, breakable block pulled to failure"),
    "nu049": (case_nu049, "nu = 0.49, plane strain (UCS: elastic range + peak)"),
    "platen10": (case_platen10, "platen velocity 10 m/s (dynamic UCS fracture)"),
    "shatter": (case_shatter, "impact at 100 m/s on a rigid wall, every joint breakable: fragments"),
    "spin": (case_spin, "rotation > 360 deg: intact square (objectivity) + fragments of a spinning plate"),
    "big": (case_big, "intact breakable block of ~1e6 triangles under load, 400 steps"),
}


def judge(rec):
    """pass / FAIL with the reason: completed with a closed balance, or stopped with a message; never NaN."""
    why = []
    if rec["nan"]:
        why.append("NaN in " + ", ".join(rec["nan"]))
    stopped = rec["outcome"].startswith("stopped")
    if not stopped and not rec["balance_error_max"] <= rec["balance_tol"]:
        why.append(f"balance error {rec['balance_error_max']:.2e} > {rec['balance_tol']:g}")
    if not stopped and rec.get("contact_created_rel_max", 0.0) > rec["balance_tol"]:
        why.append(f"contact created {rec['contact_created_rel_max']:.2e} of the energy scale")
    if "elastic_tol" in rec and rec["elastic_over_kinetic_intact_max"] > rec["elastic_tol"]:
        why.append(f"rigid rotation stored {rec['elastic_over_kinetic_intact_max']:.2e} KE")
    if "rotation_intact_deg" in rec and not stopped and rec["rotation_intact_deg"] < 360:
        why.append("rotated < 360 deg")
    if stopped and ("step" not in rec["outcome"] or "unstable" not in rec["outcome"]):
        why.append("stopped without a clear message")
    return ("pass" if not why else "FAIL") + (": " + "; ".join(why) if why else ""), stopped


# ------------------------------------------------------------------------------- output

def _g(x, fmt=".2e"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def markdown(doc):
    lines = [f"# Stability study, {doc['device']}", "",
             f"- device: {doc['device']} ({doc['device_kind']}; {json.dumps(doc['device_info'])})",
             f"- Warp {doc['warp_version']}, warpfdem {doc['warpfdem_version']} (commit {doc['git_commit']}), "
             f"Python {doc['python']}, date {doc['date']}",
             f"- every case at the automatic time step (0.8 x the Gershgorin bound dt_critical); balance tolerance "
             f"{BALANCE_TOL_CONTACT:g} of the energy scale with contact, {BALANCE_TOL:g} without; balance error sampled "
             "every history row (lab tests) or every <= 200 steps (builder scenes) and at the end",
             "- contact created: the largest energy put in by contact (contact work below the friction loss) over the run, "
             "over the largest energy scale of the run (tolerance as for the balance)", ""]
    lines += ["| case | stresses | triangles | precision | steps | dt/dt_crit | outcome | max bal. err | end bal. err "
              "| tol | contact created | NaN | wall [s] | verdict |",
              "|---|---|---:|---|---:|---:|---|---:|---:|---:|---:|---|---:|---|"]
    for r in doc["runs"]:
        if "error" in r:
            lines.append(f"| {r['case']} | {r['stresses']} | | | | | error: {r['error']} | | | | | | "
                         f"{r.get('wall_seconds', 0):.1f} | FAIL |")
            continue
        outc = r["outcome"] if len(r["outcome"]) < 60 else r["outcome"][:200] + "..."
        lines.append(f"| {r['case']} | {r['stresses']} | {r['triangles']} | {r['precision']} | {r['steps']} | "
                     f"{r['dt_ratio']:.2f} | {outc} | {_g(r['balance_error_max'])} | {_g(r['balance_error_end'])} | "
                     f"{r['balance_tol']:g} | {_g(r.get('contact_created_rel_max'))} | "
                     f"{'none' if not r['nan'] else ', '.join(r['nan'])} | {r['wall_seconds']:.1f} | {r['verdict']} |")
    lines += ["", "Case details:", ""]
    for r in doc["runs"]:
        if "error" in r:
            continue
        d = [f"dt = {r['dt']:.3g} s (dt_crit {r['dt_critical']:.3g} s)", f"t = {r['simulated_time']:.3g} s",
             f"broken joints {r['broken_joints']} of {r['joints']}", f"{r['balance_samples']} balance samples"]
        if "run_status" in r:
            d.append(f"run status '{r['run_status'][:300]}'")
            d.append(f"peak {_g(r['peak_stress'] and r['peak_stress'] / 1e6, '.2f')} MPa")
            d.append(f"E {_g(r['youngs_modulus'] and r['youngs_modulus'] / 1e9, '.2f')} GPa, nu {_g(r['poisson_ratio'], '.3f')}")
            if r.get("summary_nulls"):
                d.append("summary.json nulls: " + ", ".join(r["summary_nulls"]))
        for k in ("aspect_ratio", "fragments", "ke_max_over_ke0", "ke_end_over_ke0", "rotation_intact_deg", "rotation_fragments_deg_min",
                  "rotation_fragments_deg_median", "elastic_over_kinetic_intact_max", "centrifugal_estimate",
                  "intact_joints_broken", "build_seconds", "input_poisson_ratio"):
            if k in r:
                d.append(f"{k} {r[k]:.4g}" if isinstance(r[k], float) else f"{k} {r[k]}")
        lines.append(f"- **{r['case']}**: " + "; ".join(d))
    lines += ["", f"Command: `{doc['command']}` ({doc['wall_seconds']} s)", ""]
    return "\n".join(lines)


def _merge(old, doc):
    done = {r["case"] for r in doc["runs"]}
    doc["runs"] += [r for r in old["runs"] if r["case"] not in done and r.get("quick") == doc["quick"]]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto", help="cpu | cuda | cuda:N | auto (CUDA if present)")
    p.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    p.add_argument("--quick", action="store_true", help="smaller meshes for a fast CPU pass")
    p.add_argument("--big-size", type=float, default=None, help="triangles of the 'big' case (default 1e6; 2e5 --quick)")
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    p.add_argument("--work", default=None, help="run directories of the lab-test cases (default: a temporary folder)")
    p.add_argument("--write-meshes", action="store_true", help="write the gmsh meshes to .gpu_meshes/stability and stop")
    args = p.parse_args(argv)
    if args.write_meshes:
        for q in (True, False):
            print(ucs_mesh_file(q))
        return
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        p.error(f"--cases: unknown {unknown} (known: {', '.join(CASES)})")
    device = resolve_device(None if args.device == "auto" else ("cuda:0" if args.device == "cuda" else args.device))
    big = args.big_size or (2e5 if args.quick else 1e6)
    work = args.work or tempfile.mkdtemp(prefix="stability-")
    name, _ = benchtools.device_description(device)
    print(f"stability study on {name} ({device}), Warp {wp.config.version}, quick={args.quick}, cases {cases}",
          flush=True)
    t_all = time.perf_counter()
    runs = []
    for c in cases:
        fn, stresses = CASES[c]
        t0 = time.perf_counter()
        try:
            rec = fn(device, args.quick, work, big) if c == "big" else fn(device, args.quick, work)
        except Exception as exc:  # a crash is a result too: tabulated, and the others go on
            traceback.print_exc()
            rec = dict(error=f"{type(exc).__name__}: {exc}")
        rec.update(case=c, stresses=stresses, quick=args.quick, wall_seconds=time.perf_counter() - t0)
        if "error" not in rec:
            rec["verdict"], _ = judge(rec)
        print(f"  {c}: {rec.get('outcome', rec.get('error'))[:200]}; max balance error "
              f"{rec.get('balance_error_max', float('nan')):.2e}; {rec.get('verdict', 'FAIL')}; "
              f"{rec['wall_seconds']:.1f} s", flush=True)
        runs.append(rec)
    doc = dict(benchtools.provenance(device, argv), quick=args.quick,
               wall_seconds=round(time.perf_counter() - t_all, 1), balance_tol=BALANCE_TOL,
               balance_tol_contact=BALANCE_TOL_CONTACT, runs=runs)
    order = list(CASES)
    path, md = benchtools.write_results(doc, args.out, _merge, lambda r: order.index(r["case"]), markdown)
    print()
    print(md)
    print(f"wrote {path} (and .md); {doc['wall_seconds']} s; lab-test run directories in {work}")


if __name__ == "__main__":
    main()
