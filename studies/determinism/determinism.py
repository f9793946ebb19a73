#!/usr/bin/env python3
"""Cost of deterministic mode (issue 7): fast vs deterministic step time, and bit-identity of reruns.

Two scenes, each run twice per mode from the same initial state through the whole Solver
(CUDA-graph step loop on CUDA, contact re-detections between chunks):

- "shattered": studies/bench_contact `build` (structured breakable rectangle, h = 1 mm,
  every joint broken, pieces jittered by 1 % of h so they overlap): couple contact of
  every triangle, broken-joint face contact and friction, the pieces pushing apart;
- "ucs": warpfdem.lab's UCS specimen (platens, platen velocity 0.5 m/s) on a structured specimen
  mesh written here (no gmsh needed), run through the stress peak into the post-peak drop
  (the first run stops once the stress falls below 0.9 x peak; every other run takes the
  same number of steps).

For each run: wall seconds per step (after a warm-up chunk that compiles and captures),
and whether the final u, v, damage, joint states and friction work equal those of the
mode's first run bit for bit. Deterministic mode: Solver(deterministic=True).

    python studies/determinism/determinism.py --device cpu              # small, quick
    python studies/determinism/determinism.py --device cuda             # ~1e5 triangles, < 60 s

Writes results/<device>-<date>.json and .md. No gmsh or matplotlib needed.
"""
import argparse
import datetime as _dt
import os
import sys
import tempfile
import time

import numpy as np
import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "bench_contact"))
import benchtools  # noqa: E402
from benchtools import device_description, git_commit, sync  # noqa: E402

wp.config.log_level = wp.LOG_WARNING
wp.config.quiet = True

import warpfdem as wf  # noqa: E402
from warpfdem import lab, mesh  # noqa: E402
from warpfdem.device import resolve_device  # noqa: E402
from warpfdem.lab import measure  # noqa: E402
from warpfdem.lab.run import make_solver  # noqa: E402

import bench_contact  # noqa: E402

DEFAULTS = {  # shattered triangles, shattered steps, UCS element size [m]
    "cuda": dict(shattered=1e5, steps=2000, ucs_h=5e-4),
    "cpu": dict(shattered=2e3, steps=500, ucs_h=2e-3),
}
UCS_W, UCS_H = 0.02, 0.04  # specimen [m]
UCS_CHUNK = 200  # steps between stress samples
UCS_MAX_STEPS = 60_000


def fingerprint(state, solver):
    return dict(u=state.u.numpy(), v=state.v.numpy(), damage=state.damage.numpy(),
                joint_state=state.joint_state.numpy(),
                friction=np.array([solver.contact.friction_dissipation()]))


def same(a, b):
    return all(np.array_equal(a[k], b[k]) for k in a)


def max_du(a, b):
    return float(np.abs(a["u"].astype(np.float64) - b["u"].astype(np.float64)).max())


def run_shattered(device, precision, n_target, steps, deterministic):
    model, state, info = bench_contact.build(n_target, device, precision, "shattered")
    sol = wf.Solver(model, contact=True, deterministic=deterministic)
    sol.step(state, sol.graph_steps)  # compiles, detects, captures
    sync(device)
    t0 = time.perf_counter()
    sol.step(state, steps)
    sync(device)
    t = time.perf_counter() - t0
    sol.check(state)
    info.update(steps=steps, couples=sol.contact.bp.n_couples, seconds_per_step=t / steps)
    return fingerprint(state, sol), info


def ucs_config(device, precision, h, mesh_file):
    return lab.validate_config({
        "test": dict(kind="ucs", width=UCS_W, height=UCS_H, platen_velocity=0.5, platen_friction_deg=5.0),
        "mesh": dict(element_size=h, file=mesh_file),
        "material": dict(density=2200.0, youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6,
                         cohesion=22e6, internal_friction_deg=35.0, fracture_friction_deg=30.0,
                         mode1_energy=30.0, mode2_energy=150.0, damping=0.1),
        "solver": dict(device=str(device), precision=precision),
        "output": dict(pictures=False, progress=False, snapshots=0),
    })


def run_ucs(device, precision, cfg, deterministic, steps=None):
    """UCS to 0.9 x peak after the peak (steps None) or exactly `steps` steps (after one warm-up chunk)."""
    spec = lab.build_specimen(cfg, device)
    sol = make_solver(cfg.replace(**{"solver.deterministic": deterministic}).solver, spec.model)
    mass = spec.model.layout.mass
    state = spec.model.state()
    sol.step(state, sol.graph_steps)
    sync(device)
    done, peak, stress = sol.graph_steps, 0.0, 0.0
    t0 = time.perf_counter()
    while (steps is None and done < UCS_MAX_STEPS) or (steps is not None and done < steps):
        n = UCS_CHUNK if steps is None else min(UCS_CHUNK, steps - done)
        sol.step(state, n)
        done += n
        stress = abs(measure.specimen_row(spec, measure.read_host(state), mass)["axial_stress"])
        peak = max(peak, stress)
        if steps is None and peak > 0 and stress < 0.9 * peak:
            break
    sync(device)
    t = time.perf_counter() - t0
    sol.check(state)
    js = state.joint_state.numpy()
    info = dict(n_triangles=spec.model.n_triangles, n_joints=spec.model.n_joints, steps=done,
                peak_stress_mpa=round(peak / 1e6, 3), final_over_peak=round(stress / peak, 3) if peak else None,
                broken=int((js != 0).sum()), couples=sol.contact.bp.n_couples,
                seconds_per_step=t / (done - sol.graph_steps))
    return fingerprint(state, sol), info


def measure_scene(name, runner, repeats=2):
    """Each mode `repeats` times: timings, identity with the mode's first run, fast vs deterministic."""
    rows, first = [], {}
    for det in (False, True):
        for r in range(repeats):
            fp, info = runner(det)
            mode = "deterministic" if det else "fast"
            if r == 0:
                first[mode] = fp
            info.update(scene=name, mode=mode, repeat=r,
                        identical_to_first=same(fp, first[mode]) if r else None,
                        max_du_to_first=max_du(fp, first[mode]) if r else None)
            rows.append(info)
            print(f"{name:9s} {mode:13s} #{r}: {1e3 * info['seconds_per_step']:.4f} ms/step"
                  + ("" if r == 0 else f", identical to #0: {info['identical_to_first']}"), flush=True)
    cross = dict(scene=name, fast_equals_deterministic=same(first["fast"], first["deterministic"]),
                 max_du=max_du(first["fast"], first["deterministic"]))
    return rows, cross


def markdown(doc):
    lines = [f"# Deterministic mode cost: {doc['device']} ({doc['date']}, {doc['precision']}, commit {doc['commit']})",
             "", "| scene | triangles | steps | couples | mode | ms/step (run 0) | ms/step (run 1) | "
             "reruns bit-identical | max abs du between reruns [m] |", "|---|---|---|---|---|---|---|---|---|"]
    for scene in dict.fromkeys(r["scene"] for r in doc["runs"]):
        for mode in ("fast", "deterministic"):
            rs = [r for r in doc["runs"] if r["scene"] == scene and r["mode"] == mode]
            r0, r1 = rs[0], rs[-1]
            lines.append(f"| {scene} | {r0['n_triangles']} | {r0['steps']} | {r0['couples']} | {mode} | "
                         f"{1e3 * r0['seconds_per_step']:.4f} | {1e3 * r1['seconds_per_step']:.4f} | "
                         f"{r1['identical_to_first']} | {r1['max_du_to_first']:.3g} |")
    lines += ["", "| scene | deterministic / fast (median ms/step) | fast == deterministic bit for bit | "
              "max abs du fast vs deterministic [m] |", "|---|---|---|---|"]
    for c in doc["cross"]:
        lines.append(f"| {c['scene']} | {c['ratio']:.3f} | {c['fast_equals_deterministic']} | {c['max_du']:.3g} |")
    ucs = [r for r in doc["runs"] if r["scene"] == "ucs"]
    if ucs:
        lines += ["", f"UCS: peak {ucs[0]['peak_stress_mpa']} MPa, stopped at {ucs[0]['final_over_peak']} x peak, "
                      f"{ucs[0]['broken']} of {ucs[0]['n_joints']} joints broken (run 0, fast)."]
    lines += ["", f"Device details: {doc['device_details']}", ""]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--shattered", type=float, default=None, help="triangles of the shattered scene")
    ap.add_argument("--steps", type=int, default=None, help="timed steps of the shattered scene")
    ap.add_argument("--ucs-h", type=float, default=None, help="UCS element size [m] (0 = skip the UCS)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args()
    device = wp.get_device(resolve_device(args.device))
    d = DEFAULTS["cuda" if device.is_cuda else "cpu"]
    n_shat = args.shattered or d["shattered"]
    steps = args.steps or d["steps"]
    ucs_h = d["ucs_h"] if args.ucs_h is None else args.ucs_h
    name, details = device_description(device)
    doc = dict(device=name, device_kind="cuda" if device.is_cuda else "cpu", device_details=details,
               date=_dt.date.today().isoformat(), commit=git_commit(), precision=args.precision,
               warp=wp.__version__, command=" ".join(sys.argv), runs=[], cross=[])
    t_all = time.perf_counter()
    scenes = [("shattered", lambda det: run_shattered(device, args.precision, n_shat, steps, det))]
    tmp = tempfile.TemporaryDirectory()
    if ucs_h > 0:
        nx, ny = round(UCS_W / ucs_h), round(UCS_H / ucs_h)
        spec = mesh.structured_rectangle(UCS_W, UCS_H, nx, ny, origin=(-0.5 * UCS_W, 0.0), pattern="alternating")
        path = os.path.join(tmp.name, "specimen.vtu")
        mesh.to_meshio(spec).write(path)
        cfg = ucs_config(device, args.precision, ucs_h, path)
        ucs_steps = {}

        def ucs(det):
            fp, info = run_ucs(device, args.precision, cfg, det, ucs_steps.get("n"))
            ucs_steps.setdefault("n", info["steps"])
            return fp, info
        scenes.append(("ucs", ucs))
    for scene_name, runner in scenes:
        rows, cross = measure_scene(scene_name, runner)
        med = {m: float(np.median([r["seconds_per_step"] for r in rows if r["mode"] == m]))
               for m in ("fast", "deterministic")}
        cross["ratio"] = med["deterministic"] / med["fast"]
        doc["runs"] += rows
        doc["cross"].append(cross)
    doc["total_seconds"] = round(time.perf_counter() - t_all, 1)
    path, md = benchtools.write_results(doc, args.out, merge=lambda old, new: None,
                                        sort_key=lambda r: (r["scene"], r["mode"] != "fast", r["repeat"]),
                                        markdown=markdown)
    print(md)
    print(f"wrote {path} ({doc['total_seconds']} s)")


if __name__ == "__main__":
    main()
