"""Batched lab tests: K specimens side by side in one model, advanced by one Solver.

Candidate evaluation in parallel (spec section 7): each specimen is one candidate, with
its own material, its own two rigid platens, its own confinement and load programmes, in
its own slot along x. The slots are separated by a gap (default the widest slot's width)
that the specimens do not cross before their tests end, so no contact couple can form
between slots; this is checked at every output interval (the slots' current x-extents must
stay apart by more than the contact range, else BatchError), not assumed. One Solver
advances all of them (on a GPU one launch per kernel for all K: K candidates cost about
one run), and each specimen is measured on its own with the rules of
labtests.run_test: its platens' reactions, its lateral nodes, its joints, its stop rule
(past the post-peak drop, or its strain limit). A specimen that has stopped keeps its
results of that moment and its platens halt (their prescribed velocity set to zero), so it
does not go on crushing next to the others; the run ends when every specimen has stopped.

The step is the minimum stable step over the specimens (the model's); history rows are
taken every `interval` steps, by default the smallest of the specimens' own sampling
intervals. A single run with the same time step and interval (labtests.run_test with
solver.time_step and interval) gives the same history up to round-off: the kernels are
per triangle and per joint, and only the order of the contact sums differs.
"""
from __future__ import annotations

import math
import os
import time

import numpy as np

from . import labtests
from .errors import BlowUpError, ConfigError, WarpFDEMError
from .io import write_history_csv
from .mesh import TriMesh
from .model import ModelBuilder

#: solver keys every specimen of a batch must share (one model, one solver)
SHARED_SOLVER_KEYS = ("device", "precision", "plane", "time_step", "time_step_safety", "nodal_damping",
                      "graph_steps", "max_steps", "deterministic")


class BatchError(WarpFDEMError):
    """Specimens of a batch came within contact range of each other (the spacing was too small)."""


def _shift(mesh: TriMesh, dx: float) -> TriMesh:
    return TriMesh(mesh.points + np.array([dx, 0.0]), mesh.triangles, mesh.material, mesh.body)


def _scatter(values, index, n):
    full = np.zeros(n, dtype=np.asarray(values).dtype)
    full[index] = values
    return full


def _check_shared_solver(cfgs):
    first = cfgs[0]["solver"]
    for i, cfg in enumerate(cfgs[1:], 1):
        for key in SHARED_SOLVER_KEYS:
            if key in first and cfg["solver"].get(key) != first[key]:
                raise ConfigError(f"solver.{key} = {cfg['solver'].get(key)!r} of batch specimen {i} differs from "
                                  f"specimen 0's {first[key]!r}: the specimens of a batch share one solver")


def build_batch(cfgs: list[dict], device=None, gap: float | None = None):
    """(model, scenes, slots) of the validated configurations side by side along x.

    Slot i spans specimen i with its platens (which reach labtests.platen_margin beyond
    it); `gap` [m] separates consecutive slots (default: the widest slot's width).
    """
    if not cfgs:
        raise ConfigError("a batch needs at least one configuration")
    _check_shared_solver(cfgs)
    meshes = [labtests.specimen_mesh(cfg) for cfg in cfgs]
    spans = []
    for m in meshes:
        x0, x1 = float(m.points[:, 0].min()), float(m.points[:, 0].max())
        margin = labtests.platen_margin(x1 - x0)
        spans.append((x0 - margin, x1 + margin))
    widest = max(b - a for a, b in spans)
    gap = widest if gap is None else float(gap)
    if not (gap >= 0 and math.isfinite(gap)):
        raise ConfigError(f"batch gap = {gap!r}: must be >= 0 [m]")
    sc = cfgs[0]["solver"]
    b = ModelBuilder(plane=sc["plane"])
    parts, slots, left = [], [], spans[0][0]  # the first specimen stays where a single run has it
    for cfg, m, (a, c) in zip(cfgs, meshes, spans):
        dx = left - a
        parts.append(labtests.add_specimen(b, cfg, _shift(m, dx)))
        slots.append((left, left + (c - a)))
        left += (c - a) + gap
    dev = None if sc["device"] == "auto" else sc["device"]
    model = b.finalize(dev if device is None else device, sc["precision"])
    scenes = [labtests.scene_of(model, p) for p in parts]
    return model, scenes, slots


def run_batch(cfgs: list[dict], device=None, interval: int | None = None, gap: float | None = None,
              out_dirs: list[str] | None = None, log=None) -> list[dict]:
    """Run the lab tests of K validated configurations in one model; one summary per configuration.

    Every summary has the keys of labtests.run_test's (peak_stress, peak_strain, E, nu,
    BD tensile_strength, status, broken_joints, crack_length, steps, simulated_time, ...)
    measured on that specimen alone, plus `patterns` (labtests.fracture_patterns) and
    `batch` (size, index, gap). energy_balance_error and wall_seconds are the whole
    batch's. out_dirs: one directory per configuration for its summary.json and
    history.csv (no run.h5: the field output of a batch is not split per specimen).
    """
    t0 = time.perf_counter()
    model, scenes, slots = build_batch(cfgs, device, gap)
    sc = cfgs[0]["solver"]
    solver = labtests.make_solver(cfgs[0], model)  # the solver keys are shared (SHARED_SOLVER_KEYS)
    state = model.state()
    if interval is None:
        interval = min(labtests.sampling_interval(cfg, s, solver.dt, solver.graph_steps)[1]
                       for cfg, s in zip(cfgs, scenes))
    K = len(cfgs)
    body = model.host["origin"][:, 0]
    slot_nodes = [np.nonzero(np.isin(body, s.bodies))[0] for s in scenes]
    platen_nodes = [np.concatenate([s.bottom_nodes, s.top_nodes]) for s in scenes]
    # a couple needs centroids within r_a + r_b + buffer (r: centroid-vertex radius), so node
    # extents farther apart than 2 r_max + buffer cannot touch
    P = model.host["X"][model.host["tri_nodes"]]
    r_max = float(np.linalg.norm(P - P.mean(1, keepdims=True), axis=2).max())
    reach = 2.0 * r_max + (solver.contact.bp.buffer if solver.contact else 0.0)
    rows = [[] for _ in range(K)]
    peak = [0.0] * K
    done = [None] * K  # per specimen: dict(status, step, time, joint_state) once stopped
    X = model.host["X"]

    def check_apart(u):
        x = X[:, 0] + u[:, 0]
        ext = [(float(x[n].min()), float(x[n].max())) for n in slot_nodes]
        for i in range(K - 1):
            if ext[i][1] + reach >= ext[i + 1][0]:
                raise BatchError(f"batch specimens {i} and {i + 1} came within contact range of each other "
                                 f"(slot {i} reaches x = {ext[i][1]:.4g} m, slot {i + 1} starts at "
                                 f"x = {ext[i + 1][0]:.4g} m): increase the gap ({slots[i + 1][0] - slots[i][1]:.4g} m)")

    def halt(i):
        vel = model.node_bc_vel.numpy()
        vel[platen_nodes[i]] = 0.0
        model.node_bc_vel.assign(vel)  # in place: captured graphs keep reading the same array

    def stop(i, status, st, js):
        done[i] = dict(status=status, step=st.step, time=st.time, joint_state=js)
        halt(i)

    def on_interval(st):
        host = labtests.read_host(st)
        check_apart(host["u"])
        for i, s in enumerate(scenes):
            if done[i] is not None:
                continue
            row = labtests.measure(s, solver, st, host=host, energies=False)
            rows[i].append(row)
            peak[i] = max(peak[i], row["axial_stress"])
            reason = labtests.stop_reason(s, cfgs[i]["test"], row, peak[i])
            if reason:
                stop(i, reason, st, labtests.specimen_joint_state(s, host["joint_state"]).copy())
        if log:
            log(f"batch: step {st.step}, {sum(d is not None for d in done)}/{K} specimens done")
        return any(d is None for d in done)

    failure = None
    try:
        check_apart(state.u.numpy())
        solver.run(state, sc["max_steps"], interval=interval, callback=on_interval)
    except BlowUpError as err:
        failure = f"stopped: {err}"
    js_end = state.joint_state.numpy()[: model.n_joints]
    balance = solver.energies(state)["balance_error"]
    wall = time.perf_counter() - t0
    out = []
    for i, (cfg, s) in enumerate(zip(cfgs, scenes)):
        d = done[i] or dict(status=failure or "complete: step limit", step=state.step, time=state.time,
                            joint_state=labtests.specimen_joint_state(s, js_end))
        js = d["joint_state"]
        joints = np.arange(model.n_joints) if s.joints is None else s.joints
        t = cfg["test"]
        summary = dict(test=t["kind"], confining_pressure=t["confining_pressure"], time_step=solver.dt,
                       triangles=int(np.isin(model.host["tri_body"], s.bodies).sum()), joints=len(joints),
                       device=str(model.device), precision=model.precision,
                       config=labtests._config_for_summary(cfg))
        summary.update(labtests.postprocess(t["kind"], rows[i], s, cfg["material_obj"], sc["plane"]))
        summary.update(
            status=d["status"], broken_joints=labtests.fracture_counts(js),
            crack_length=labtests.crack_length(model, _scatter(js, joints, model.n_joints), joints), steps=d["step"], simulated_time=d["time"],
            energy_balance_error=balance, wall_seconds=wall,
            patterns=labtests.fracture_patterns(X, model.host["joint_nodes"][joints], js, t["kind"],
                                                diameter=s.width, center_x=s.center_x),
            batch=dict(size=K, index=i, gap=slots[1][0] - slots[0][1] if K > 1 else 0.0, interval=interval),
        )
        out.append(summary)
        if out_dirs:
            os.makedirs(out_dirs[i], exist_ok=True)
            labtests.write_summary(os.path.join(out_dirs[i], "summary.json"), summary)
            write_history_csv(os.path.join(out_dirs[i], "history.csv"), rows[i])
    return out
