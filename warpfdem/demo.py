"""The default case: a direct tension test of a mortar-like specimen, run to fracture.

Uses only the core engine (no contact): a rectangle W x H, bottom on rollers, top pulled
at constant velocity after a smooth ramp, until the stress drops after the peak. Reports
what a laboratory would: stress-strain curve, apparent and 3-D E, peak (tensile)
strength, broken joints by mode, energies.
"""
from __future__ import annotations

import csv
import json
import os
import time

import numpy as np

from . import mesh
from .errors import BlowUpError
from .materials import Material
from .model import ModelBuilder
from .solver import Solver

MORTAR = Material(density=2200.0, youngs_modulus=23e9, poisson_ratio=0.21, tensile_strength=6e6,
                  cohesion=20e6, internal_friction_deg=35.0, fracture_friction_deg=30.0,
                  mode1_energy=20.0, mode2_energy=100.0, damping=0.1)


def slope_between(stress, strain, lo=0.4, hi=0.6):
    """Secant-fit slope of stress against strain between lo and hi of the peak (pre-peak part)."""
    k = int(np.argmax(stress))
    s, e = stress[: k + 1], strain[: k + 1]
    sel = (s >= lo * s[k]) & (s <= hi * s[k])
    if sel.sum() < 2:
        return float("nan")
    return float(np.polyfit(e[sel], s[sel], 1)[0])


def direct_tension(out_dir="runs/tension", width=0.02, height=0.04, element_size=0.001, velocity=0.05,
                   material: Material = MORTAR, device=None, precision="float32", seed=0,
                   stop_after_peak=0.3, max_strain=2e-3, progress=True) -> dict:
    """Run the test; write summary.json and history.csv into out_dir; return the summary."""
    t_wall = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    m = mesh.rectangle(width, height, element_size, seed=seed)
    b = ModelBuilder(plane="strain")
    b.add_body(m, b.add_material(material))
    eps = 1e-9 * height
    b.fix(lambda X: X[:, 1] < eps, "y")
    b.fix(lambda X: (X[:, 1] < eps) & (X[:, 0] < eps), "x")
    c_p = np.sqrt(material.p_wave_modulus("strain") / material.density)
    ramp = 10 * height / c_p
    b.prescribe_velocity(lambda X: X[:, 1] > height - eps, (0.0, velocity), "y", program=b.add_program(0.0, ramp))
    model = b.finalize(device, precision)
    solver = Solver(model)
    state = model.state()
    X = model.host["X"]
    top = np.nonzero(X[:, 1] > height - eps)[0]
    band = np.abs(X[:, 1] - 0.5 * height) < 0.15 * height
    left = np.nonzero(band & (X[:, 0] < eps))[0]
    right = np.nonzero(band & (X[:, 0] > width - eps))[0]

    strain_to_peak = material.tensile_strength / material.youngs_modulus
    steps_to_peak = strain_to_peak * height / velocity / solver.dt
    interval = max(20, int(steps_to_peak / 150))
    rows = []
    peak = 0.0
    status = "complete"
    print_every = max(1, int(steps_to_peak / interval / 5))

    def record(st):
        nonlocal peak
        react = st.reaction.numpy()[top, 1].sum()
        u = st.u.numpy()
        js = st.joint_state.numpy()[: model.n_joints]
        stress = react / width  # the reaction holding the top nodes: tension positive
        strain = u[top, 1].mean() / height
        lateral = (u[right, 0].mean() - u[left, 0].mean()) / width
        peak = max(peak, stress)
        e = solver.energies(st)
        rows.append(dict(step=st.step, time=st.time, axial_strain=strain, lateral_strain=lateral, axial_stress=stress,
                         broken=int((js > 0).sum()), mode1=int((js == 1).sum()), mode2=int((js == 2).sum()),
                         mixed=int((js == 3).sum()), kinetic=e["kinetic"], elastic=e["elastic"],
                         joint_elastic=e["joint_elastic"], fracture=e["fracture"], damping=e["damping"],
                         external_work=e["external_work"], balance_error=e["balance_error"]))
        if progress and len(rows) % print_every == 0:
            r = rows[-1]
            print(f"step {r['step']:>8d}  t {r['time']:.3e} s  stress {r['axial_stress'] / 1e6:8.3f} MPa  "
                  f"broken {r['broken']:>5d}", flush=True)
        if peak > 0 and stress < stop_after_peak * peak and rows[-1]["broken"] > 0:
            return False
        return strain < max_strain

    try:
        solver.run(state, int(10 * steps_to_peak) + 10 * interval, interval=interval, callback=record)
    except BlowUpError as err:
        status = f"stopped: {err}"
    with open(os.path.join(out_dir, "history.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    stress = np.array([r["axial_stress"] for r in rows])
    strain = np.array([r["axial_strain"] for r in rows])
    lateral = np.array([r["lateral_strain"] for r in rows])
    E_app = slope_between(stress, strain)
    # nu' = -d(lateral)/d(axial) over the same 40-60 % window (plane strain: apparent constants)
    k = int(np.argmax(stress))
    sel = (stress[: k + 1] >= 0.4 * stress[k]) & (stress[: k + 1] <= 0.6 * stress[k])
    nu_app = float(-np.polyfit(strain[: k + 1][sel], lateral[: k + 1][sel], 1)[0]) if sel.sum() >= 2 else float("nan")
    nu3 = nu_app / (1 + nu_app)
    last = rows[-1]
    summary = dict(
        test="direct_tension", status=status, peak_stress=float(stress.max()),
        youngs_modulus=E_app * (1 - nu3 ** 2), poisson_ratio=nu3,
        apparent_youngs_modulus=E_app, apparent_poisson_ratio=nu_app,
        broken_joints=dict(total=last["broken"], mode1=last["mode1"], mode2=last["mode2"], mixed=last["mixed"]),
        steps=last["step"], time_step=solver.dt, simulated_time=last["time"],
        wall_seconds=time.perf_counter() - t_wall, triangles=model.n_triangles, joints=model.n_joints,
        device=str(model.device), precision=precision, energy_balance_error=last["balance_error"],
        input_tensile_strength=material.tensile_strength,
    )
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary
