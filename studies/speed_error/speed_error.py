#!/usr/bin/env python3
"""Speed against error of the UCS and BD examples (issue 5).

One factor at a time around the example's defaults (float32, time-step safety 0.8,
the default penalties, the example's element size h), each run's wall time against its
error relative to a converged float64 reference of the same test (finest h, safety 0.5,
default penalties):

    element size   UCS h = 4, 2.5, 1.6, 1.0, 0.7 mm; BD h = 3, 2, 1.4, 1.0, 0.7 mm
    safety         0.5, 0.8, 0.95 (fraction of the Gershgorin critical step)
    precision      float32, float64
    penalty        0.5, 1, 2, 4 x the default joint and contact penalties (10 E each)
    with --loading (issue 20 item 5):
    loading rate   0.5, 2 x the example's platen speed
    programme      test.loading = two_speed (fast_factor 4 and 8; quasi-static from 0.7 x the
                   estimated peak strain), against the default constant speed
    breakage chunks solver.contact_breakage_chunks = 8 (a contact re-detection takes up to 8
                   chunks' breaks; studies/lab_ucs), against the default 1

Errors: UCS |E/E_ref - 1| and |peak/peak_ref - 1| (the run's error is the larger);
BD |f_t/f_t,ref - 1| (Hondros strength). Why the reference is converged: the same
reference settings at the second-finest h ("reference-coarser") give the change
between the two finest sizes, written beside the table.

Meshes come from a cache (--mesh-cache, default <repo>/.gpu_meshes/speed_error): a
file per (test, h) there is loaded (mesh.file), else the mesh is generated with gmsh
(the driver's generator, the example's seed) and written there. `--mesh-only` fills
the cache for every h of the grid (run it where gmsh is installed; the GPU host has
none).

Outputs results/<device>-<date>.json + .md (table, Pareto front, cheapest run within
1/2/5 %); `--plot RESULTS.json` draws <results stem>-pareto.png (matplotlib, imported
only there: the GPU host has none).

    python3 studies/speed_error/speed_error.py --mesh-only            # here, with gmsh
    python3 studies/speed_error/speed_error.py --quick --device cpu    # a few CPU minutes
    python3 studies/speed_error/speed_error.py --device cuda --budget-seconds 280 [--loading]
    python3 studies/speed_error/speed_error.py --plot studies/speed_error/results/X.json
"""
import argparse
import datetime
import math
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.dirname(HERE))
import benchtools  # noqa: E402

DEFAULT_CACHE = os.path.join(REPO, ".gpu_meshes", "speed_error")
DEFAULT_OUT = os.path.join(HERE, "results")

#: per test: example config, element sizes of the full grid [m] (coarse to fine), of --quick
TESTS = {
    "ucs": dict(config=os.path.join(REPO, "examples", "ucs.toml"),
                sizes=(4e-3, 2.5e-3, 1.6e-3, 1.0e-3, 0.7e-3), quick_sizes=(4e-3, 2.5e-3)),
    "bd": dict(config=os.path.join(REPO, "examples", "bd.toml"),
               sizes=(3e-3, 2e-3, 1.4e-3, 1.0e-3, 0.7e-3), quick_sizes=(3e-3, 2e-3)),
}
SAFETIES = (0.5, 0.8, 0.95)
PRECISIONS = ("float32", "float64")
PENALTY_FACTORS = (0.5, 1.0, 2.0, 4.0)
QUICK_SAFETIES = (0.8, 0.95)
QUICK_PENALTY_FACTORS = (1.0,)  # the CPU minutes go to the references
#: --loading: the platen speed x the example's (studies/loading_rate), and the speed programmes
#: (test.loading; "two_speed:f=8" sets test.fast_factor = 8)
VELOCITY_FACTORS = (0.5, 2.0)
PROGRAMMES = ("two_speed", "two_speed:f=8")
#: --loading: the re-detection lever (the loading string's ":b=N", benchtools.loading_overrides)
BREAKAGE = ("constant:b=8",)
DEFAULT = dict(safety=0.8, precision="float32", penalty=1.0, velocity=1.0, loading="constant")  # h: the example's
REFERENCE = dict(safety=0.5, precision="float64", penalty=1.0, velocity=1.0, loading="constant")  # h: the finest
#: error tolerances [-] for which the cheapest run is reported
TOLERANCES = (0.01, 0.02, 0.05)
#: output off: the study times the solver, not the HDF5 snapshots or pictures
QUIET = ["output.pictures=false", "output.progress=false", "output.snapshots=0", "output.checkpoint_every=0"]


# ------------------------------------------------------------------------- the grid

def run_key(r):
    return (r["test"], r["h"], r["safety"], r["precision"], r["penalty"], r.get("velocity", 1.0),
            r.get("loading", "constant"))


def grid(test, quick, loading=False):
    """The one-factor-at-a-time runs of one test: dicts of test, h [m], safety, precision,
    penalty factor and role (the factor varied, or default / reference / reference-coarser)."""
    t = TESTS[test]
    sizes = t["quick_sizes"] if quick else t["sizes"]
    from warpfdem import lab

    h0 = sizes[0] if quick else lab.load_config(t["config"]).mesh.element_size
    safeties = QUICK_SAFETIES if quick else SAFETIES
    precisions = PRECISIONS
    penalties = QUICK_PENALTY_FACTORS if quick else PENALTY_FACTORS
    centre = dict(test=test, h=h0, **DEFAULT)
    runs = [dict(centre, role="default")]
    runs += [dict(centre, h=h, role="element size") for h in sizes]
    runs += [dict(centre, safety=s, role="safety") for s in safeties]
    runs += [dict(centre, precision=p, role="precision") for p in precisions]
    runs += [dict(centre, penalty=f, role="penalty") for f in penalties]
    if loading:
        runs += [dict(centre, velocity=f, role="loading rate") for f in VELOCITY_FACTORS]
        runs += [dict(centre, loading=p, role="programme") for p in PROGRAMMES]
        runs += [dict(centre, loading=p, role="breakage chunks") for p in BREAKAGE]
    fine = sorted(sizes)
    runs.append(dict(test=test, h=fine[0], role="reference", **REFERENCE))
    runs.append(dict(test=test, h=fine[1], role="reference-coarser", **REFERENCE))
    unique, seen = [], set()
    for r in runs:  # the first role wins: default, then the factor, then the references
        if run_key(r) not in seen:
            seen.add(run_key(r))
            unique.append(r)
    return unique


# ------------------------------------------------------------------------- meshes

def mesh_path(cache, test, cfg):
    t, h, seed = cfg.test, cfg.mesh.element_size, cfg.mesh.seed
    shape = f"d{t.diameter * 1e3:g}mm" if test == "bd" else f"{t.width * 1e3:g}x{t.height * 1e3:g}mm"
    return os.path.join(cache, f"{test}-{shape}-h{h * 1e3:g}mm-seed{seed}.vtu")


def cached_mesh(cache, test, cfg):
    """Path of the specimen mesh of cfg in the cache; generated with gmsh (as the driver
    does, same seed) and written there when missing."""
    from warpfdem import mesh as meshmod

    path = mesh_path(cache, test, cfg)
    if os.path.isfile(path):
        return path
    try:
        import gmsh  # noqa: F401 (only whether it is installed)
    except ImportError:
        raise SystemExit(f"speed_error: no cached mesh {path} and no gmsh here: fill the cache with "
                         f"`python3 studies/speed_error/speed_error.py --mesh-only` where gmsh is installed") from None
    t, h, seed = cfg.test, cfg.mesh.element_size, cfg.mesh.seed
    m = (meshmod.disc(t.diameter, h, seed=seed, center=(0.0, 0.0)) if test == "bd"
         else meshmod.rectangle(t.width, t.height, h, seed=seed))
    os.makedirs(cache, exist_ok=True)
    tmp = path + ".tmp.vtu"
    meshmod.to_meshio(m).write(tmp)
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------- one run

def run_config(r, device, cache):
    """The validated config of run r (example + overrides, specimen mesh from the cache)."""
    from warpfdem import lab

    path = TESTS[r["test"]]["config"]
    over = QUIET + [f"mesh.element_size={r['h']!r}", f"solver.time_step_safety={r['safety']!r}",
                    f'solver.precision="{r["precision"]}"', f'solver.device="{device}"']
    base = lab.load_config(path, over)
    mat = base.material
    if r["penalty"] != 1.0:  # the joint and contact penalties scale together (p_t follows p_n)
        over += [f"material.fracture_penalty={r['penalty'] * mat.joint_penalty!r}",
                 f"material.contact_penalty={r['penalty'] * mat.normal_contact_penalty!r}"]
        if mat.tangential_penalty > 0:
            over.append(f"material.tangential_penalty={r['penalty'] * mat.tangential_penalty!r}")
    if r.get("velocity", 1.0) != 1.0:  # x the example's speed (or the automatic one)
        over.append(f"test.platen_velocity={r['velocity'] * lab.config.platen_velocity(base)!r}")
    over += benchtools.loading_overrides(r.get("loading", "constant"))
    over.append(f'mesh.file="{cached_mesh(cache, r["test"], base)}"')
    return lab.load_config(path, over)


def planned_time_step(cfg):
    """(dt [s], model triangles) of a config, from the specimen the driver builds (no run)."""
    from warpfdem import lab
    from warpfdem.lab.run import make_solver

    spec = lab.build_specimen(cfg)
    return make_solver(cfg.solver, spec.model).dt, spec.model.n_triangles


def execute(r, cfg):
    """Run the lab test; the row of the results table (measured values, no errors yet).

    test_ended: the test reached its end (past the post-peak drop, or its strain limit), so its
    measurements are those of a finished test; a step limit or a blow-up is not.
    """
    from warpfdem import lab

    with tempfile.TemporaryDirectory() as d:
        s = lab.run_lab(cfg, out_dir=d)
    row = dict(r, h_mm=r["h"] * 1e3, status=s.status, test_ended=s.test_ended, triangles=s.triangles,
               joints=s.joints, steps=s.steps, time_step=s.time_step, wall_seconds=s.wall_seconds, device=s.device,
               youngs_modulus=s.youngs_modulus, poisson_ratio=s.poisson_ratio, peak_stress=s.peak_stress,
               tensile_strength=s.bts, broken_joints=s.broken_joints["total"],  # BD: 2 P / (pi D)
               quasi_static=s.quasi_static, loading_programme=s.loading,
               detections=(s.loop_counters or {}).get("detections"))
    row["us_per_step"] = 1e6 * s.wall_seconds / max(s.steps, 1)
    return row


def warm_up(device, cache, precisions):
    """Compile (or load) every kernel of both precisions outside the timed runs; seconds spent."""
    from warpfdem import lab

    t0 = time.perf_counter()
    h = TESTS["ucs"]["sizes"][0]
    for p in precisions:
        cfg = run_config(dict(test="ucs", h=h, precision=p, safety=0.8, penalty=1.0), device, cache)
        cfg = cfg.replace(**{"solver.max_steps": 2 * cfg.solver.graph_steps})
        with tempfile.TemporaryDirectory() as d:
            lab.run_lab(cfg, out_dir=d)
    return time.perf_counter() - t0


# ------------------------------------------------------------------------- cost model

class CostModel:
    """Predicted wall time [s] of a run from its steps and model triangles.

    wall = steps * (a + b * triangles): a is the per-step launch cost (Python-side launches
    on the CPU, about 0.5 ms a step here; graph replays on a GPU), b the per-triangle-step
    work. Until three finished runs of different sizes allow a least-squares fit of both,
    the device's prior (a, b) is scaled by the mean ratio of measured to predicted time.
    """

    PRIORS = {"cuda": (40e-6, 1e-9), "cpu": (5e-4, 1.5e-7)}  # [s per step], [s per triangle-step]

    def __init__(self, is_cuda):
        self.prior = self.PRIORS["cuda" if is_cuda else "cpu"]
        self.a, self.b = self.prior
        self.samples = []  # (steps, triangles, wall [s])

    def add(self, steps, triangles, wall):
        import numpy as np

        self.samples.append((steps, triangles, wall))
        S = np.array(self.samples, dtype=float)
        a0, b0 = self.prior
        k = float(np.mean(S[:, 2] / (S[:, 0] * (a0 + b0 * S[:, 1]))))
        self.a, self.b = k * a0, k * b0
        if len(S) >= 3 and np.ptp(S[:, 1]) > 0.2 * S[:, 1].mean():
            A = np.stack([S[:, 0], S[:, 0] * S[:, 1]], 1)
            (a, b), *_ = np.linalg.lstsq(A, S[:, 2], rcond=None)
            if a > 0 and b > 0:
                self.a, self.b = float(a), float(b)

    def predict(self, steps, triangles):
        return steps * (self.a + self.b * triangles)


# ------------------------------------------------------------------------- errors

def rel(x, ref):
    if x is None or ref is None or not (math.isfinite(x) and math.isfinite(ref)) or ref == 0:
        return None
    return x / ref - 1.0


def add_errors(rows, test):
    """Errors of each row of one test against its reference row (signed, [-]); the reference."""
    ref = next((r for r in rows if r["role"] == "reference" and r["test_ended"]), None)
    default = next((r for r in rows if r["role"] == "default"), None)
    for r in rows:
        for name, other in (("error", ref), ("change_vs_default", default)):
            if other is None:
                r[name] = None
                continue
            if test == "bd":
                e = dict(tensile_strength=rel(r["tensile_strength"], other["tensile_strength"]))
            else:
                e = dict(youngs_modulus=rel(r["youngs_modulus"], other["youngs_modulus"]),
                         peak_stress=rel(r["peak_stress"], other["peak_stress"]))
            vals = [abs(v) for v in e.values() if v is not None]
            e["max"] = max(vals) if len(vals) == len(e) and r["test_ended"] else None
            r[name] = e
    return ref


def pareto_front(rows):
    """Runs (not the reference) that no other run beats in both wall time and error."""
    pts = [r for r in rows if r["role"] != "reference" and r.get("error") and r["error"]["max"] is not None]
    front = []
    for r in sorted(pts, key=lambda r: (r["wall_seconds"], r["error"]["max"])):
        if not front or r["error"]["max"] < front[-1]["error"]["max"]:
            front.append(r)
    return front


def cheapest_within(rows, tol):
    ok = [r for r in rows if r["role"] != "reference" and r.get("error") and r["error"]["max"] is not None
          and r["error"]["max"] <= tol]
    return min(ok, key=lambda r: r["wall_seconds"]) if ok else None


# ------------------------------------------------------------------------- report

def label(r):
    extra = (f", v x{r.get('velocity', 1.0):g}" if r.get("velocity", 1.0) != 1.0 else "") + (
        f", {r['loading']}" if r.get("loading", "constant") != "constant" else "")
    return f"h {r['h'] * 1e3:g} mm, s {r['safety']:g}, {r['precision']}, p x{r['penalty']:g}{extra}"


def pct(x, signed=True):
    return "-" if x is None else (f"{100 * x:+.2f}" if signed else f"{100 * x:.2f}")


def markdown(doc):
    lines = [f"# Speed against error ({doc['mode']} grid, {doc['device']}, {doc['date']})", "",
             f"Device: {doc['device']} ({doc['device_kind']}), commit {doc['commit']}. Warm-up (kernel compile/load, "
             f"not in the runs): {doc['warmup_seconds']:.1f} s; runs {doc['run_seconds']:.1f} s"
             + (f" of a {doc['budget_seconds']:g} s budget" if doc["budget_seconds"] else "") + ".",
             "Error: relative to the test's reference (float64, finest h, safety 0.5, default penalties); "
             "'change' is relative to the default run. Penalty x f scales the joint and contact penalties "
             "(default 10 E each).", ""]
    for test in doc["tests"]:
        rows = [r for r in doc["runs"] if r["test"] == test]
        ref = doc["references"].get(test)
        front = {run_key(r) for r in pareto_front(rows)}
        strength = "f_t BD [MPa]" if test == "bd" else "peak [MPa]"
        lines += [f"## {test.upper()}", ""]
        if test == "bd":
            head = "| role | h [mm] | safety | precision | penalty | triangles | steps | wall [s] | us/step | " \
                   f"{strength} | error [%] | change [%] | Pareto | status |"
        else:
            head = "| role | h [mm] | safety | precision | penalty | triangles | steps | wall [s] | us/step | " \
                   f"E [GPa] | nu | {strength} | err E [%] | err peak [%] | error [%] | change E, peak [%] | " \
                   "Pareto | status |"
        lines += [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
        for r in sorted(rows, key=lambda r: (r["wall_seconds"])):
            e, c = r.get("error") or {}, r.get("change_vs_default") or {}
            common = (f"| {r['role']}{_variant(r)} | {r['h'] * 1e3:g} | {r['safety']:g} | {r['precision']} | x{r['penalty']:g} | "
                      f"{r['triangles']} | {r['steps']} | {r['wall_seconds']:.1f} | {r['us_per_step']:.0f} | ")
            mark = "yes" if run_key(r) in front else ""
            if test == "bd":
                lines.append(common + f"{_mpa(r['tensile_strength'])} | {pct(e.get('tensile_strength'))} | "
                             f"{pct(c.get('tensile_strength'))} | {mark} | {r['status']} |")
            else:
                lines.append(common + f"{_gpa(r['youngs_modulus'])} | {_f(r['poisson_ratio'], 4)} | "
                             f"{_mpa(r['peak_stress'])} | {pct(e.get('youngs_modulus'))} | {pct(e.get('peak_stress'))} "
                             f"| {pct(e.get('max'), False)} | {pct(c.get('youngs_modulus'))}, "
                             f"{pct(c.get('peak_stress'))} | {mark} | {r['status']} |")
        lines.append("")
        conv = doc["convergence"].get(test)
        if conv:
            lines.append(f"Reference convergence: the reference settings at h = {conv['h_coarser'] * 1e3:g} mm differ "
                         f"from the reference (h = {conv['h_reference'] * 1e3:g} mm) by "
                         + ", ".join(f"{k} {pct(v)} %" for k, v in conv["change"].items() if k != "max") + ".")
        elif ref is None:
            lines.append("No reference run: errors not computed.")
        for tol in TOLERANCES:
            best = cheapest_within(rows, tol)
            lines.append(f"- cheapest run within {100 * tol:g} %: "
                         + (f"{label(best)} ({best['wall_seconds']:.1f} s, error {pct(best['error']['max'], False)} %)"
                            if best else "none"))
        lines.append("")
    if doc["skipped"]:
        lines += ["## Skipped for the budget", ""]
        lines += [f"- {s['test']}: {label(s)} ({s['role']}), predicted {s['predicted_seconds']:.0f} s" for s in doc["skipped"]]
        lines.append("")
    return "\n".join(lines)


def _variant(r):
    """ (v x0.5)" / " (two_speed:f=8)" for the loading factors' runs, else ""."""
    v, p = r.get("velocity", 1.0), r.get("loading", "constant")
    return (f" (v x{v:g})" if v != 1.0 else "") + (f" ({p})" if p != "constant" else "")


def _mpa(x):
    return "-" if x is None or not math.isfinite(x) else f"{x / 1e6:.3f}"


def _gpa(x):
    return "-" if x is None or not math.isfinite(x) else f"{x / 1e9:.3f}"


def _f(x, n):
    return "-" if x is None or not math.isfinite(x) else f"{x:.{n}f}"


# ------------------------------------------------------------------------- plot

def plot(path):
    """<results stem>-pareto.png: error against wall time per test, the Pareto front joined."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401 (matplotlib.ticker below)

    with open(path) as f:
        doc = json.load(f)
    tests = doc["tests"]
    fig, axes = plt.subplots(1, len(tests), figsize=(6.2 * len(tests), 4.8), squeeze=False)
    colours = {"default": "k", "element size": "tab:blue", "safety": "tab:orange", "precision": "tab:green",
               "penalty": "tab:red", "reference-coarser": "tab:purple", "loading rate": "tab:brown",
               "programme": "tab:cyan", "breakage chunks": "tab:olive"}
    floor = 1e-3  # [%] errors below this are drawn at it (log axis)
    for ax, test in zip(axes[0], tests):
        rows = [r for r in doc["runs"] if r["test"] == test and r.get("error") and r["error"]["max"] is not None
                and r["role"] != "reference"]
        for role, colour in colours.items():
            sel = [r for r in rows if r["role"] == role]
            if sel:
                ax.scatter([r["wall_seconds"] for r in sel], [max(100 * r["error"]["max"], floor) for r in sel],
                           c=colour, label=role, s=36, zorder=3)
        for r in rows:
            ax.annotate(f"{r['h'] * 1e3:g}/{r['safety']:g}/{r['precision'][-2:]}/x{r['penalty']:g}"
                        + (f"/v{r.get('velocity', 1.0):g}" if r.get("velocity", 1.0) != 1.0 else "")
                        + ("/" + r["loading"].replace("two_speed", "2s") if r.get("loading", "constant") != "constant"
                           else ""),
                        (r["wall_seconds"], max(100 * r["error"]["max"], floor)), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        front = pareto_front(rows)
        if front:
            ax.step([r["wall_seconds"] for r in front], [max(100 * r["error"]["max"], floor) for r in front],
                    where="post", c="0.4", lw=1, ls="--", label="Pareto front", zorder=2)
        ref = doc["references"].get(test)
        if ref:
            ax.axvline(ref["wall_seconds"], c="0.7", lw=0.8, ls=":", label="reference wall time")
        ax.set_xscale("log")
        ax.set_yscale("log")
        plain = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(matplotlib.ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(plain)
            axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("wall time [s]")
        ax.set_ylabel("error vs reference [%]" + (" (max of E, peak)" if test != "bd" else " (BD strength)"))
        ax.set_title(f"{test.upper()} ({doc['device']}, {doc['mode']})", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.text(0.01, 0.01, "labels: h [mm] / safety / precision / penalty factor", fontsize=7)
    fig.tight_layout()
    out = os.path.splitext(path)[0] + "-pareto.png"
    fig.savefig(out, dpi=130)
    print(out)
    return out


# ------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="auto", help="cpu, cuda, cuda:0, auto")
    ap.add_argument("--quick", action="store_true", help="the small CPU subset (2 sizes, coarsest-h centre)")
    ap.add_argument("--tests", default="ucs,bd")
    ap.add_argument("--budget-seconds", type=float, default=0.0,
                    help="skip the runs predicted to overrun this (the most expensive first); 0 = no limit")
    ap.add_argument("--loading", action="store_true",
                    help="add the loading-rate (0.5, 2 x the platen speed), programme (test.loading) and "
                         "breakage-chunks (solver.contact_breakage_chunks) factors")
    ap.add_argument("--max-steps", type=int, default=0, help="solver.max_steps of every run (a smoke test)")
    ap.add_argument("--mesh-cache", default=DEFAULT_CACHE)
    ap.add_argument("--mesh-only", action="store_true", help="fill the mesh cache for every h of the grid, then stop")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--plot", metavar="RESULTS.json", help="draw the Pareto plot of a results file, then stop")
    args = ap.parse_args(argv)
    if args.plot:
        if not os.path.isfile(args.plot):
            raise SystemExit(f"--plot {args.plot}: no such results file")
        plot(args.plot)
        return
    if not (args.budget_seconds >= 0 and math.isfinite(args.budget_seconds)):
        raise SystemExit(f"--budget-seconds {args.budget_seconds:g}: must be >= 0 (0 = no limit)")
    tests = [t.strip() for t in args.tests.split(",") if t.strip()]
    for t in tests:
        if t not in TESTS:
            raise SystemExit(f"--tests: unknown test {t!r} (known: {', '.join(TESTS)})")

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warpfdem import lab

    if args.mesh_only:
        for t in tests:
            for h in TESTS[t]["sizes"]:
                cfg = lab.load_config(TESTS[t]["config"], [f"mesh.element_size={h!r}"])
                print(cached_mesh(args.mesh_cache, t, cfg))
        return

    from warpfdem.device import resolve_device

    dev = resolve_device(None if args.device == "auto" else args.device)
    device = str(dev)
    name, details = benchtools.device_description(dev)
    t_start = time.perf_counter()
    runs = [r for t in tests for r in grid(t, args.quick, args.loading)]
    warmup = warm_up(device, args.mesh_cache, sorted({r["precision"] for r in runs}))
    print(f"warm-up {warmup:.1f} s on {name}; {len(runs)} runs", flush=True)

    cost = CostModel(dev.is_cuda)
    plans = {}
    for r in runs:  # dt and size of every run from its scene, before any is run
        cfg = run_config(r, device, args.mesh_cache)
        if args.max_steps:
            cfg = cfg.replace(**{"solver.max_steps": args.max_steps})
        plans[run_key(r)] = (cfg,) + planned_time_step(cfg)
    rows, skipped = [], []
    sim_time = {}  # per test: simulated time [s] of its default run, to predict steps = sim_time / dt
    t_runs = time.perf_counter()

    def predicted(r):
        _, dt, n_tri = plans[run_key(r)]
        return cost.predict(sim_time.get(r["test"], 0.0) / dt / r.get("velocity", 1.0), n_tri)

    # the defaults first (cheap, calibrate the cost model), then the references (needed for the
    # errors), then the rest from the cheapest up, so that a budget drops the most expensive
    must = [r for r in runs if r["role"] == "default"] + [r for r in runs if r["role"] == "reference"]
    rest = [r for r in runs if r["role"] not in ("default", "reference")]
    queue = list(must)
    while queue or rest:
        if not queue:
            rest.sort(key=predicted)
            queue.append(rest.pop(0))
        r = queue.pop(0)
        elapsed = time.perf_counter() - t_runs
        guess = predicted(r) if r["test"] in sim_time else float("nan")
        if args.budget_seconds and r not in must and elapsed + guess > args.budget_seconds:
            skipped.append(dict(r, predicted_seconds=guess))
            continue
        cfg = plans[run_key(r)][0]
        row = execute(r, cfg)
        row["predicted_seconds"] = guess if math.isfinite(guess) else None
        cost.add(row["steps"], row["triangles"], row["wall_seconds"])
        if row["role"] == "default" and row["test_ended"]:
            sim_time[r["test"]] = row["steps"] * row["time_step"]
        rows.append(row)
        shown = row["tensile_strength"] if r["test"] == "bd" else row["peak_stress"]
        print(f"{r['test']:3s} {r['role']:17s} {label(r):40s} {row['triangles']:6d} tri {row['steps']:7d} steps "
              f"{row['wall_seconds']:7.1f} s  E {_gpa(row['youngs_modulus']):>7s} GPa  {_mpa(shown):>8s} MPa  "
              f"{row['status']}", flush=True)
    if args.budget_seconds and skipped:
        print(f"budget {args.budget_seconds:g} s: skipped {len(skipped)} runs: "
              + "; ".join(f"{s['test']} {label(s)}" for s in skipped))

    references, convergence = {}, {}
    for t in tests:
        trows = [r for r in rows if r["test"] == t]
        ref = add_errors(trows, t)
        if ref:
            references[t] = dict(h=ref["h"], wall_seconds=ref["wall_seconds"], youngs_modulus=ref["youngs_modulus"],
                                 poisson_ratio=ref["poisson_ratio"], peak_stress=ref["peak_stress"],
                                 tensile_strength=ref["tensile_strength"])
            nb = next((r for r in trows if r["role"] == "reference-coarser"), None)
            if nb and nb.get("error"):
                convergence[t] = dict(h_reference=ref["h"], h_coarser=nb["h"], change=nb["error"])
    doc = dict(study="speed_error", mode="quick" if args.quick else "full", date=datetime.date.today().isoformat(),
               device=name, device_kind="cuda" if dev.is_cuda else "cpu", device_details=details,
               commit=benchtools.git_commit(), tests=tests, budget_seconds=args.budget_seconds or None,
               warmup_seconds=warmup, run_seconds=time.perf_counter() - t_runs,
               total_seconds=time.perf_counter() - t_start, references=references, convergence=convergence,
               cost_model=dict(per_step_seconds=cost.a, per_triangle_step_seconds=cost.b),
               runs=rows, skipped=skipped)
    if args.quick:
        doc["date"] += "-quick"
    path, md = benchtools.write_results(doc, args.out, merge=lambda old, new: None,
                                        sort_key=lambda r: (r["test"], r["wall_seconds"]), markdown=markdown)
    print(md)
    print(path)


if __name__ == "__main__":
    main()
