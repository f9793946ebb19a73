"""LabRun: the one lab-test run loop, over K >= 1 specimens in one model.

A single run is K = 1 (with its run directory: run.h5 + XDMF, checkpoints, resume); a batch
is K > 1 specimens side by side (candidate evaluation in calibration, spec section 7), each
measured on its own, and each with its own stop. Every history row of every specimen is
taken by the one interval callback: measure (warpfdem.lab.measure), record crack events,
decide the next interval, stop.

History spacing (per specimen, `_Track._next_interval`): the coarse interval spaces about
output.history_points rows up to the earlier of the estimated peak and the strain limit;
once joints break (or 1 % soften) it is capped at an eighth of that near the peak, and a
controller keeps the stress change per row near (1 - stop_after_peak) x peak /
POST_PEAK_ROWS, cutting the interval by up to 16x or doubling it per row (never below a
thousandth of a P-wave transit), so the post-peak drop is resolved row by row and the
stop lands within a row of stop_after_peak x peak. A batch advances to the nearest next
row of its running specimens, and measures only the specimens whose row is due: each keeps
the row steps its single run would have (rows of the whole batch for every specimen at the
least interval cost K^2: ~2 000 rows each for 8 UCS candidates side by side).

A batch's slots are separated by a gap the specimens do not cross before their tests end
(checked at every row: BatchError, not assumed). A specimen that has stopped keeps its
results of that moment and is fixed where it stands (Control.fix: every node held at 0 m/s,
its kinetic energy leaving as reaction work; only its triangles pay for the prescribed
velocities' reads from then on), so it does not go on crushing under its
confinement, send fragments toward its neighbours, or break joints that make the whole batch
re-detect its contacts; the run ends when every specimen has stopped.
"""
from __future__ import annotations

import logging
import math
import os
import time

import numpy as np

from .. import checkpoint
from ..errors import BlowUpError, ConfigError, WarpFDEMError
from ..io import RunWriter
from ..solver import Solver
from ..state import HostMirror
from . import files, interrupt, measure
from .config import LabConfig, estimated_peak_strain, validate
from .console import Console
from .result import CENSORED, HISTORY_SIGN_CONVENTION, SIGN_CONVENTION, LabResult
from .specimen import Specimen, build_model

#: history rows reach run.h5 in batches at least this often [s] (and before every checkpoint)
HISTORY_FLUSH_SECONDS = 2.0
#: the controller aims at this many rows from the peak to the stop
POST_PEAK_ROWS = 80
#: the finest history interval: this fraction of a P-wave transit of the specimen (a brittle
#: specimen drops from its peak to 0.7 of it in a fraction of a transit)
MIN_INTERVAL_TRANSITS = 1.0 / 1000.0
#: near the peak (stress above NEAR_PEAK of the running peak, or joints softening or breaking)
#: rows come at least every COARSE_FRACTION of the coarse interval
NEAR_PEAK = 0.8
COARSE_FRACTION = 1.0 / 8.0
#: past this many times the estimated peak strain the coarse history spacing follows the steps run
#: so far (the estimate missed: e.g. a BD on cushion strips ran to 6x it, with rows every 6 steps)
ESTIMATE_MISSED = 1.5
#: an event snapshot when the broken joints grew by this share since the last snapshot (or
#: EVENT_SNAPSHOT_JOINTS of the specimen's joints, whichever is more)
EVENT_SNAPSHOT_GROWTH = 0.1
EVENT_SNAPSHOT_JOINTS = 0.002

#: solver keys every specimen of a batch must share (one model, one solver)
SHARED_SOLVER_KEYS = ("device", "precision", "plane", "time_step", "time_step_safety", "nodal_damping",
                      "graph_steps", "max_steps", "deterministic", "contact_breakage_chunks")


class BatchError(WarpFDEMError):
    """Specimens of a batch came within contact range of each other (the spacing was too small)."""


def _checkpoint_changes(out_dir, cfg: LabConfig) -> tuple[dict, dict, list[str]]:
    """(saved, now, changed): the result-affecting keys of out_dir's checkpoint and of cfg, and those whose
    values differ (sorted). A damaged checkpoint raises ConfigError."""
    extra = checkpoint.read_extra(os.path.join(out_dir, files.CHECKPOINT_FILE))
    saved = extra.get("config")
    if saved is None:
        saved = validate(files.saved_config(out_dir)).result_keys()
    now = cfg.result_keys()
    return saved, now, sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))


def resumable(out_dir, cfg: LabConfig) -> bool:
    """out_dir holds a readable checkpoint of a run of cfg (the same result-affecting keys): `resume=True`
    continues it to the result of a run never interrupted. What a caller that reruns killed runs by itself
    (warpfdem calibrate) asks before it starts one again from step 0. A checkpoint whose run file is gone
    (a tidy-up that removed the bulk files) cannot be continued: the run starts again."""
    if not all(os.path.isfile(os.path.join(out_dir, f)) for f in (files.CHECKPOINT_FILE, files.RUN_FILE)):
        return False
    try:
        return not _checkpoint_changes(out_dir, cfg)[2]
    except ConfigError:  # damaged, or its config.json unreadable: start again
        return False


def make_solver(sc, model) -> Solver:
    """The Solver of a lab model from a [solver] section (contact on: platens, fragments)."""
    return Solver(model, time_step=sc.time_step, safety=sc.time_step_safety, nodal_damping=sc.nodal_damping,
                  graph_steps=sc.graph_steps, contact=dict(breakage_chunks=sc.contact_breakage_chunks),
                  deterministic=sc.deterministic, profile=sc.profile)


def _check_shared_solver(cfgs):
    first = cfgs[0].solver
    for i, cfg in enumerate(cfgs[1:], 1):
        for key in SHARED_SOLVER_KEYS:
            if getattr(cfg.solver, key) != getattr(first, key):
                raise ConfigError(f"solver.{key} = {getattr(cfg.solver, key)!r} of batch specimen {i} differs from "
                                  f"specimen 0's {getattr(first, key)!r}: the specimens of a batch share one solver")


class _Track:
    """One specimen's measurement state: rows, events, running peak, next interval, stop."""

    def __init__(self, spec: Specimen, dt: float, graph_steps: int, fixed_interval: int | None):
        cfg = spec.config
        t = cfg.test
        self.spec = spec
        strain_end = min(estimated_peak_strain(cfg), t.max_axial_strain)
        time_est = spec.load_start + spec.ramp + spec.programme.time_to_strain(strain_end)
        self.steps_est = time_est / dt
        self.strain_end, self.graph_steps = strain_end, graph_steps
        per_row = int(round(self.steps_est / cfg.output.history_points / graph_steps))
        self.coarse = max(graph_steps, per_row * graph_steps)
        self.finest = max(1, min(self.coarse, int(MIN_INTERVAL_TRANSITS * spec.transit_time() / dt)))
        self.fixed = fixed_interval
        self.interval = fixed_interval or self.coarse
        self.due = None  # the step of its next row (LabRun._run sets it)
        self.rows: list[dict] = []
        self.events: list[dict] = []
        self.peak = 0.0
        self.peak_row = 0  # index of the peak's row
        self.status: str | None = None  # set when the specimen's test ends
        self.final_js = None  # its joint states then
        self.final_step = self.final_time = None
        self.prev_js = None

    # -- checkpoint
    def state_dict(self) -> dict:
        return dict(rows=self.rows, events=self.events, interval=self.interval, peak=self.peak, peak_row=self.peak_row,
                    programme=self.spec.programme.state_dict())

    def load_state_dict(self, d: dict, joint_state):
        self.rows, self.events = list(d["rows"]), list(d["events"])
        self.interval, self.peak, self.peak_row = int(d["interval"]), float(d["peak"]), int(d["peak_row"])
        self.prev_js = np.asarray(joint_state).copy()
        if "programme" in d:  # (a checkpoint written before test.loading: constant speed)
            self.spec.programme.load_state_dict(d["programme"])

    # -- one row
    def observe(self, row: dict, host: dict, layout) -> str | None:
        """Record a row (and the crack events since the last one); returns why the test ends, or None."""
        spec, t = self.spec, self.spec.config.test
        js = host["joint_state"]
        if self.prev_js is None:
            self.prev_js = np.zeros_like(js)
        self.events += measure.new_events(spec.joints, self.prev_js, js, host["mode_ratio"], layout["X"],
                                          layout["joint_nodes"], layout["joint_props_of_joint"], row["step"],
                                          row["time"], row)
        self.prev_js = js.copy()
        self.rows.append(row)
        if row["axial_strain"] > ESTIMATE_MISSED * self.strain_end:
            # the peak estimate was far too low (a compliant set-up, a strong specimen): space the rows
            # for the test as long as it has run, or the near-peak cap (coarse / 8) makes them thousands
            per_row = int(round(row["step"] / self.spec.config.output.history_points / self.graph_steps))
            self.coarse = max(self.coarse, per_row * self.graph_steps)
        if row["axial_stress"] > self.peak:
            self.peak, self.peak_row = row["axial_stress"], len(self.rows) - 1
        loading = row["time"] > spec.load_start + spec.ramp
        if loading and self.peak > 0 and row["broken"] > 0 and row["axial_stress"] < t.stop_after_peak * self.peak:
            return "complete"
        if (t.stop_past_peak_strain > 0 and loading and self.peak > 0 and row["broken"] > 0
                and row["axial_strain"] > (1.0 + t.stop_past_peak_strain) * self.rows[self.peak_row]["axial_strain"]):
            return "complete"  # the running peak is taken as the test's (a later, higher one is not seen)
        if t.stop_above_stress > 0 and row["axial_stress"] > t.stop_above_stress:
            return (f"{CENSORED}: axial stress above test.stop_above_stress = {t.stop_above_stress / 1e6:.6g} MPa "
                    "(the peak is a lower bound)")
        if row["axial_strain"] > t.max_axial_strain:
            return (f"strain limit: test.max_axial_strain = {t.max_axial_strain:g} reached "
                    + ("before a post-peak drop" if row["broken"] else "with no joint broken"))
        self.interval = self._next_interval()
        return None

    def _next_interval(self) -> int:
        """The steps to the next row: coarse in the elastic stage; once a joint breaks or measure.SOFTENING_ALERT of
        them soften, at most COARSE_FRACTION of coarse near the peak (or while the damage grows) and cut
        (by up to 16x per row) so that the stress changes by about (1 - stop_after_peak) x peak /
        POST_PEAK_ROWS per row; never below `finest`."""
        if self.fixed:
            return self.fixed
        rows = self.rows
        if len(rows) < 2:
            return self.interval
        r, prev = rows[-1], rows[-2]
        if not measure.cracking(r, len(self.spec.joints)):
            return min(self.coarse, 2 * self.interval)
        grew = r["broken"] > prev["broken"] or r["softening"] > prev["softening"]
        near = r["axial_stress"] >= NEAR_PEAK * self.peak
        cap = max(self.finest, int(self.coarse * COARSE_FRACTION)) if (grew or near) else self.coarse
        target = (1.0 - self.spec.config.test.stop_after_peak) * self.peak / POST_PEAK_ROWS
        change = abs(r["axial_stress"] - prev["axial_stress"])
        factor = 2.0 if change <= 0 else min(2.0, max(1.0 / 16.0, target / change))
        return int(min(cap, max(self.finest, round(self.interval * factor))))

    @property
    def past_peak(self) -> bool:
        """The latest row lies after the peak, with joints broken (the post-peak branch)."""
        return self.peak_row < len(self.rows) - 1 and self.rows[-1]["broken"] > 0

    def end(self, status, step, time_, js):
        self.status, self.final_step, self.final_time = status, step, time_
        self.final_js = np.asarray(js)[self.spec.joints].copy()


class _Snapshots:
    """When a single run writes a field snapshot: periodically in steps, and as joints break."""

    def __init__(self, out, steps_est: float, n_joints: int):
        self.period = 2.0 * steps_est / out.snapshots if out.snapshots else 0.0
        self.next_step = self.period
        self.budget = out.event_snapshots
        self.min_growth = max(1, int(math.ceil(EVENT_SNAPSHOT_JOINTS * n_joints)))
        self.last_broken = 0

    def due(self, step: int, broken: int) -> bool:
        if self.period and step >= self.next_step:
            while self.next_step <= step:
                self.next_step += self.period
            self.last_broken = broken
            return True
        grown = broken - self.last_broken
        if self.budget > 0 and grown >= max(self.min_growth, EVENT_SNAPSHOT_GROWTH * self.last_broken):
            self.budget -= 1
            self.last_broken = broken
            return True
        return False

    def state_dict(self):
        return dict(next_step=self.next_step, budget=self.budget, last_broken=self.last_broken)

    def load_state_dict(self, d):
        self.next_step, self.budget, self.last_broken = float(d["next_step"]), int(d["budget"]), int(d["last_broken"])


class LabRun:
    """The lab tests of K >= 1 validated configurations in one model, advanced by one Solver.

    out_dirs: one run directory per specimen. A single run (K = 1) writes run.h5 (+ XDMF),
    checkpoints and pictures there (default: its output.dir); a batch writes each specimen's
    summary.json, history.csv and crack_events.csv (the field output of a batch is not split).
    interval: a fixed history interval [steps] instead of the adaptive one (a batch and the
    single runs it is checked against share one). resume: continue the single run in
    out_dirs[0] from its checkpoint, to the result of a run never interrupted (bit-identical
    on the CPU). specimens: Specimens made by hand instead of from the configs (one each).
    """

    def __init__(self, configs, *, device=None, gap: float | None = None, interval: int | None = None,
                 out_dirs: list | None = None, resume: bool = False, log=None, specimens: list | None = None):
        self.t0 = time.perf_counter()
        cfgs = [validate(c) for c in (configs if isinstance(configs, (list, tuple)) else [configs])]
        if not cfgs:
            raise ConfigError("a lab run needs at least one configuration")
        _check_shared_solver(cfgs)
        self.configs = cfgs
        self.K = len(cfgs)
        if out_dirs is None and self.K == 1:
            out_dirs = [cfgs[0].output.dir]
        self.out_dirs = [os.fspath(d) for d in out_dirs] if out_dirs else None
        if resume and (self.K != 1 or not self.out_dirs):
            raise ConfigError("resume continues a single run in its directory")
        self.resume = resume
        self.log = log
        # specimens: made by hand (e.g. with a weak zone, Specimen.materials), one per config
        self.specimens = list(specimens) if specimens else [Specimen.from_config(c) for c in cfgs]
        self.model, self.slots = build_model(self.specimens, device, gap)
        self.solver = make_solver(cfgs[0].solver, self.model)
        self.state = self.model.state()
        self._mirror = HostMirror(self.state, measure.HOST_ARRAYS)  # a history row's reads, one wait
        self.tracks = [_Track(s, self.solver.dt, self.solver.graph_steps, interval) for s in self.specimens]
        h = self.model.layout
        self._slot_nodes = [np.nonzero(np.isin(h.origin[:, 0], s.bodies))[0] for s in self.specimens]
        self.layout = dict(X=h.X, joint_nodes=h.joint_nodes, joint_props_of_joint=h.joint_props_of_joint)
        self.mass = np.asarray(h.mass, np.float64)  # [kg/m] per node
        self.writer = None
        self.resumed_at = []

    @property
    def coarse_interval(self) -> int:
        """[steps] the smallest of the specimens' coarse history intervals (about output.history_points
        rows to the estimated peak): a fixed interval a batch and its single-run checks can share."""
        return min(tr.coarse for tr in self.tracks)

    # ------------------------------------------------------------------ the loop
    def run(self) -> list[LabResult]:
        """Run every specimen's test to its end; one LabResult per configuration."""
        single = self.K == 1 and self.out_dirs is not None
        if single:
            self._open_files()
        elif self.out_dirs:
            for d in self.out_dirs:
                os.makedirs(d, exist_ok=True)
        try:
            return self._run(single)
        except BaseException as exc:
            if self.writer is not None:  # a file every HDF5 reader opens, labelled incomplete
                self.writer.close(complete=False)
            if getattr(self, "console", None) is not None:
                self.console.end(f"run ended by {type(exc).__name__}: {exc}")
            raise

    def _run(self, single) -> list[LabResult]:
        solver, state = self.solver, self.state
        apart = self._separation_check()
        failure = None
        try:
            apart(state.u.numpy())
            for tr in self.tracks:
                tr.due = state.step + tr.interval
            first = min(tr.interval for tr in self.tracks if tr.status is None)
            solver.run(state, self.configs[0].solver.max_steps - state.step, interval=first,
                       callback=lambda st: self._on_interval(st, single, apart))
        except BlowUpError as err:
            failure = f"stopped: {err}"
        js_end = state.joint_state.numpy()[: self.model.n_joints]
        limit = self.configs[0].solver.max_steps
        for tr in self.tracks:
            if tr.status is None:
                tr.end(failure or f"incomplete: step limit (solver.max_steps = {limit}) before the test ended",
                       state.step, state.time, js_end)
        balance = solver.energies(state)["balance_error"]
        results = [self._result(i, tr, balance) for i, tr in enumerate(self.tracks)]
        if single:
            self._close_files(results[0])
            r = results[0]
            self.console.end(f"{r.test}: {r.status}; peak {r.peak_stress / 1e6:.3f} MPa"
                             + (f", bts {r.bts / 1e6:.3f} MPa" if r.bts is not None else "")
                             + f"; {r.steps} steps, {r.history_rows} history rows ({r.post_peak_rows} after the "
                             f"peak), {r.wall_seconds:.1f} s", r.warnings)
        elif self.out_dirs:
            for d, r, tr in zip(self.out_dirs, results, self.tracks):
                files.write_json(os.path.join(d, files.SUMMARY_FILE), r.to_json())
                files.write_tables(d, tr.rows, tr.events)
        return results

    def _on_interval(self, st, single, apart):
        interrupt.raise_pending()  # a Ctrl-C Python dropped (it landed in a weakref callback) stops the run here
        timer = self.solver.timer  # the parts of the solver's "callback" phase: callback/read, /energies, ...
        t0 = time.perf_counter()
        host = measure.read_host(st, self._mirror)
        apart(host["u"])
        step, t = st.step, st.time
        t0 = timer.end("callback/read", t0)
        energies = self.solver.latest_energies(st) if single else None
        t0 = timer.end("callback/energies", t0)
        for i, (tr, spec) in enumerate(zip(self.tracks, self.specimens)):
            # ended, or (in a batch) the batch stopped for another specimen's row
            if tr.status is not None or (self.K > 1 and step < tr.due):
                continue
            row = dict(step=step, time=t)
            row.update(measure.specimen_row(spec, host, self.mass))
            if energies is not None:
                row.update({k: energies[k] for k in ENERGY_COLUMNS})
            reason = tr.observe(row, host, self.layout)
            if reason:
                tr.end(reason, step, t, host["joint_state"])
                if self.K > 1:
                    self._halt(i)
            else:
                self._follow_programme(tr, spec)
                tr.due = step + tr.interval
        t0 = timer.end("callback/measure", t0)
        if single:
            try:
                return self._single_row(st, host)
            finally:
                timer.end("callback/files", t0)  # history file, snapshots, console, checkpoints
        if self.log:
            self.log(f"batch: step {step}, {sum(tr.status is not None for tr in self.tracks)}/{self.K} specimens done")
        running = [tr.due - step for tr in self.tracks if tr.status is None]
        return min(running) if running else False

    def _single_row(self, st, host):
        tr, out = self.tracks[0], self.configs[0].output
        row = tr.rows[-1]
        self.writer.append_history(row)
        if self._snaps.due(st.step, row["broken"]):
            self._snapshot(st)
        self.console.row(st.step, st.time, row, tr.peak, post_peak=tr.past_peak)
        if tr.status is not None:
            return False
        if out.checkpoint_every and len(tr.rows) % out.checkpoint_every == 0:
            self.writer.flush_history()  # the checkpoint's n_history rows must be in the file
            checkpoint.save(self._ckpt_path, self.solver, st, dict(
                track=tr.state_dict(), snapshots=self._snaps.state_dict(), n_history=self.writer.n_history,
                n_snapshots=self.writer.n_snapshots, step=st.step, wall_seconds=time.perf_counter() - self.t0,
                resumed_at_steps=self.resumed_at, config=self.configs[0].result_keys()))
        return tr.interval

    # ------------------------------------------------------------------ batch helpers
    def _separation_check(self):
        if self.K == 1:
            return lambda u: None
        h = self.model.layout
        slot_nodes = self._slot_nodes
        # a couple needs centroids within r_a + r_b + buffer (r: centroid-vertex radius), so node
        # extents farther apart than 2 r_max + buffer cannot touch
        P = h.X[h.tri_nodes]
        r_max = float(np.linalg.norm(P - P.mean(1, keepdims=True), axis=2).max())
        reach = 2.0 * r_max + (self.solver.contact.bp.buffer if self.solver.contact else 0.0)
        X, slots = h.X, self.slots

        def check(u):
            x = X[:, 0] + u[:, 0]
            ext = [(float(x[n].min()), float(x[n].max())) for n in slot_nodes]
            for i in range(self.K - 1):
                if ext[i][1] + reach >= ext[i + 1][0]:
                    raise BatchError(
                        f"batch specimens {i} and {i + 1} came within contact range of each other (slot {i} reaches "
                        f"x = {ext[i][1]:.4g} m, slot {i + 1} starts at x = {ext[i + 1][0]:.4g} m): increase the "
                        f"gap ({slots[i + 1][0] - slots[i][1]:.4g} m)")
        return check

    def _follow_programme(self, tr, spec):
        """The speed programme (test.loading) at a row: the platens' new speed, and rows close enough to ramp it."""
        prog = spec.programme
        v = prog.update(tr.rows[-1], len(spec.joints))
        if v is not None:  # in place in the Control, as _halt
            self.solver.control.prescribe_velocity(spec.bottom_nodes, (0.0, v))
            self.solver.control.prescribe_velocity(spec.top_nodes, (0.0, -v))
        cap = prog.max_interval_time()
        if cap is not None and not tr.fixed:
            tr.interval = max(1, min(tr.interval, int(cap / self.solver.dt)))

    def _halt(self, i):
        # the Control, not the Model, holds what may change during a run; set in place, so
        # captured graphs keep reading the same arrays
        self.solver.control.fix(self._slot_nodes[i])

    # ------------------------------------------------------------------ files of a single run
    def _open_files(self):
        out_dir, cfg, tr = self.out_dirs[0], self.configs[0], self.tracks[0]
        os.makedirs(out_dir, exist_ok=True)
        self._ckpt_path = os.path.join(out_dir, files.CHECKPOINT_FILE)
        self._snaps = _Snapshots(cfg.output, tr.steps_est, len(self.specimens[0].joints))
        self._last_snapshot_step = None
        base = self._summary_base()
        run_h5 = os.path.join(out_dir, files.RUN_FILE)
        if self.resume:
            if not os.path.isfile(self._ckpt_path):
                raise ConfigError(f"--resume {out_dir}: no {files.CHECKPOINT_FILE} there (killed before its first "
                                  "checkpoint, or output.checkpoint_every = 0): run it again from the start")
            self._check_resumed_config(out_dir, cfg)
            extra = checkpoint.load(self._ckpt_path, self.solver, self.state)
            tr.load_state_dict(extra["track"], self.state.joint_state.numpy()[: self.model.n_joints])
            self._snaps.load_state_dict(extra["snapshots"])
            self.t0 -= extra["wall_seconds"]
            self.resumed_at = list(extra["resumed_at_steps"]) + [extra["step"]]
            self.writer = RunWriter(run_h5, self.model, base, append=True, keep_history=extra["n_history"],
                                    keep_snapshots=extra["n_snapshots"], flush_seconds=HISTORY_FLUSH_SECONDS)
        else:
            self.writer = RunWriter(run_h5, self.model, base, flush_seconds=HISTORY_FLUSH_SECONDS)
            files.save_config(out_dir, cfg)
            if os.path.exists(self._ckpt_path):  # an earlier run's: it does not belong to this run.h5
                os.unlink(self._ckpt_path)
        spec = self.specimens[0]
        self.console = Console(os.path.join(out_dir, files.LOG_FILE), cfg.output.progress, cfg.kind,
                               estimated_peak_strain(cfg), cfg.test.stop_after_peak)
        self.console.start(
            f"{cfg.kind} in {out_dir}{' (resumed at step ' + str(self.state.step) + ')' if self.resume else ''}: "
            f"{self.model.n_triangles} triangles, {self.model.n_joints} joints on {self.model.device} "
            f"({self.model.precision}); dt {self.solver.dt:.3e} s; platens at {spec.velocity:.3g} m/s"
            + (f" ({spec.programme.fast:.3g} m/s in the elastic stage: test.loading = two_speed)"
               if spec.programme.two_speed else "")
            + f"; about {tr.steps_est:.3g} steps to the estimated peak")
        for w in spec.sanity_warnings():
            self.console.say(f"warning: {w}", logging.WARNING)
        # until the run ends, summary.json says it is incomplete (a killed run leaves it so)
        files.write_json(os.path.join(out_dir, files.SUMMARY_FILE),
                         dict(self._result(0, tr, float("nan"), partial=True).to_json(), status="incomplete"))

    def _check_resumed_config(self, out_dir, cfg: LabConfig):
        """Refuse a resume whose result-affecting config differs from the checkpoint's (naming the keys)."""
        saved, now, changed = _checkpoint_changes(out_dir, cfg)
        if changed:
            k = changed[0]
            more = f" (and {', '.join(changed[1:])})" if len(changed) > 1 else ""
            raise ConfigError(f"--resume {out_dir}: {k} = {now.get(k)!r} differs from the run's {saved.get(k)!r}"
                              f"{more}: a resumed run must have the config it was started with")

    def _summary_base(self) -> dict:
        cfg = self.configs[0]
        return dict(test=cfg.kind, triangles=self.model.n_triangles, joints=self.model.n_joints,
                    device=str(self.model.device), precision=self.model.precision, config=cfg.to_dict(),
                    history_units=measure.HISTORY_UNITS, crack_event_units=measure.EVENT_COLUMNS,
                    sign_convention=SIGN_CONVENTION, history_sign_convention=HISTORY_SIGN_CONVENTION)

    def _snapshot(self, st):
        self.writer.write_state(st, self.solver.triangle_fields(st)[0])
        self._last_snapshot_step = st.step

    def _close_files(self, result: LabResult):
        out_dir, tr = self.out_dirs[0], self.tracks[0]
        if self._last_snapshot_step != self.state.step:  # the final state, once (a repeated frame blanks ParaView's)
            self._snapshot(self.state)
        summary = result.to_json()
        files.write_tables(out_dir, tr.rows, tr.events)
        self.writer.close(attrs=dict(summary=summary), complete=result.complete,
                          tables={files.EVENTS_GROUP: files.event_columns(tr.events)})
        files.write_json(os.path.join(out_dir, files.SUMMARY_FILE), summary)
        if result.test_ended:  # nothing left to resume
            if os.path.exists(self._ckpt_path):
                os.unlink(self._ckpt_path)
            checkpoint.remove_stale_temporaries(self._ckpt_path)
        if self.configs[0].output.pictures:
            from .figures import lab_pictures

            lab_pictures(out_dir, tr.rows, tr.events, tr.spec.kind, diameter=tr.spec.width)

    # ------------------------------------------------------------------ results
    def _result(self, i: int, tr: _Track, balance: float, partial: bool = False) -> LabResult:
        spec, cfg = tr.spec, tr.spec.config
        r = LabResult(test=spec.kind, status=tr.status or "incomplete", confining_pressure=cfg.test.confining_pressure,
                      platen_velocity=spec.velocity, loading=spec.programme.summary(), time_step=self.solver.dt,
                      triangles=self.model.n_triangles if self.K == 1 else spec.triangles,
                      joints=self.model.n_joints if self.K == 1 else len(spec.joints),
                      device=str(self.model.device), precision=self.model.precision, config=cfg.to_dict(),
                      resumed_at_steps=list(self.resumed_at))
        r.warnings.extend(spec.sanity_warnings())
        if partial:
            return r
        measure_rows(r, tr.rows, spec, cfg.solver.plane)
        js = tr.final_js
        jn = self.model.layout.joint_nodes[spec.joints]
        X = self.model.layout.X
        r.broken_joints = measure.fracture_counts(js)
        r.crack_length = measure.crack_length(X, jn, js)
        r.patterns = measure.fracture_patterns(X, jn, js, spec.kind, diameter=spec.width, center_x=spec.center[0])
        r.crack_events = len(tr.events)
        r.crack_energy = float(sum(e["energy"] for e in tr.events))
        r.crack_events_cumulative = measure.cumulative_events(tr.events)
        if spec.kind == "bd":
            peak_step = tr.rows[tr.peak_row]["step"] if tr.rows else None
            r.bd_crack_origin = measure.bd_crack_origin(tr.events, spec.center, spec.width, peak_step)
            o = r.bd_crack_origin
            if o["found"] and not o["valid"]:
                r.warnings.append(
                    f"bd_crack_origin: the first Mode I break lies {o['distance']:.2f} D from the centre (> "
                    f"{o['max_distance']:.2f} D): the crack started near a platen, an invalid Brazilian test (ISRM); "
                    f"a finer mesh (mesh.element_size) or a curved-jaw/cushioned loading moves it to the centre")
            if o.get("mode1_before_peak") == 0 and "first_break_mode" in o:
                r.warnings.append(
                    f"bd_crack_origin: no Mode I break by the peak (step {peak_step}): the disc's contact crushed "
                    f"first (its first break: mode {o['first_break_mode']} at {o['first_break_distance']:.2f} D), "
                    f"so the BD strength is not a splitting strength; a wider or softer loading (test.bd_loading, "
                    f"test.cushion_width, test.cushion_youngs_modulus) spreads the contact")
        r.steps, r.simulated_time = int(tr.final_step), float(tr.final_time)
        r.energy_balance_error = balance
        r.wall_seconds = time.perf_counter() - self.t0
        r.phase_seconds = dict(self.solver.phase_seconds, profiled=self.solver.profile)
        bp = self.solver.contact.bp if self.solver.contact else None
        r.loop_counters = dict(self.solver.counters, detections=getattr(bp, "detections", 0))
        if self.K > 1:
            r.batch = dict(size=self.K, index=i, gap=self.slots[1][0] - self.slots[0][1], interval=tr.fixed)
        return r


ENERGY_COLUMNS = ("kinetic", "elastic", "joint_elastic", "fracture", "damping", "friction", "contact_elastic",
                  "external_work", "balance_error")


def measure_rows(r: LabResult, rows: list[dict], spec, plane: str):
    """Fill r's strengths, moduli, thresholds and quasi-static indicators from a specimen's history rows."""
    if not rows:
        return
    col = {k: np.array([row[k] for row in rows]) for k in rows[0]}
    s, e = col["axial_stress"], col["axial_strain"]
    k = int(np.argmax(s))
    r.peak_stress, r.peak_strain = float(s[k]), float(e[k])
    r.history_rows, r.post_peak_rows = len(rows), len(rows) - 1 - k
    if spec.kind == "bd":
        P = float(col["platen_force"].max())
        r.peak_load_per_thickness = P
        r.bts = 2.0 * P / (math.pi * spec.width)
    else:
        if spec.kind == "ucs":
            r.ucs = r.peak_stress
        if len(rows) > 3:
            moduli = measure.elastic_moduli(e, s, col.get("lateral_strain"), k, plane)
            for key, v in moduli.items():
                setattr(r, key, v)
            warning = measure.elastic_fit_warning(moduli)
            if warning:
                r.warnings.append(warning)
        for key, v in measure.crack_thresholds(s, col["broken"], col.get("volumetric_strain"), k).items():
            setattr(r, key, v)
    work = measure.platen_work(col["platen_force"], col["platen_displacement"])
    r.quasi_static = q = measure.quasi_static(col, work, k)
    if q["rows"] and not q["ok"]:
        r.warnings.append(
            f"quasi_static: before the peak the platen forces differ by up to {q['force_mismatch']:.1%} (limit "
            f"{q['max_force_mismatch']:.0%}) and the specimen's kinetic energy reaches {q['kinetic_ratio']:.2%} of "
            f"the platen work (limit {q['max_kinetic_ratio']:.0%}): the test is dynamic; lower "
            f"test.platen_velocity (0 = automatic) or raise material.damping")
