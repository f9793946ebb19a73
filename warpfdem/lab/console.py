"""What a single lab run tells its user while it runs: the console and run.log.

On a terminal a rich progress bar runs toward the estimated peak strain and, past the
peak, reads how far the stress has dropped towards the stop; elsewhere (a pipe, a log
file, CI) the same news comes as whole lines, about 20 per run. Every line also goes to
`run.log` in the run directory through `logging` (logger "warpfdem.run"), with the
start (scene, device, time step), the warnings and the end.
"""
from __future__ import annotations

import logging
import sys
import threading
import time

log = logging.getLogger("warpfdem.run")

#: a notice when the first step has not returned after this long [s]: Warp is compiling
COMPILE_NOTICE_SECONDS = 3.0
#: lines (not on a terminal) per run, about
PLAIN_LINES = 20


class Console:
    """Progress of one specimen's test (show=False: run.log only)."""

    def __init__(self, log_path: str | None, show: bool, kind: str, peak_strain_estimate: float,
                 stop_after_peak: float):
        self.kind, self.eps_est, self.stop = kind, max(peak_strain_estimate, 1e-12), stop_after_peak
        self.show = show
        self.tty = show and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self._handler = None
        if log_path:
            self._handler = logging.FileHandler(log_path, mode="a", encoding="utf-8")
            self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            log.addHandler(self._handler)
        log.setLevel(logging.INFO)
        log.propagate = False
        self._progress = self._task = None
        self._next_plain = 0.0
        self._next_drop = 0.0
        self._timer = None

    # -- lines
    def say(self, msg: str, level=logging.INFO):
        log.log(level, msg)
        if self.show:
            if self._progress is not None:
                self._progress.console.print(msg, markup=False, highlight=False)
            else:
                sys.stderr.write(msg + "\n")
                sys.stderr.flush()

    def start(self, msg: str):
        self.say(msg)
        if self.tty:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                                      TimeElapsedColumn(), transient=False)
            self._progress.start()
            self._task = self._progress.add_task(f"{self.kind}: to the peak", total=1.0, info="")
        self._timer = threading.Timer(COMPILE_NOTICE_SECONDS, self._compiling)
        self._timer.daemon = True
        self._timer.start()

    def _compiling(self):
        self.say("preparing the first step: Warp compiles its kernels on first use on this machine "
                 "(tens of seconds; cached afterwards)")

    def row(self, step: int, sim_time: float, row: dict, peak: float, post_peak: bool):
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        stress = row["tensile_stress"] if self.kind == "bd" else row["axial_stress"]
        if post_peak:
            frac = 1.0
            info = f"post-peak: {row['axial_stress'] / peak:5.1%} of the peak (stops at {self.stop:.0%})"
        else:
            frac = min(0.99, max(0.0, row["axial_strain"] / self.eps_est))
            info = f"{frac:4.0%} of the estimated peak strain"
        line = (f"{self.kind}: step {step:>9d}  t {sim_time:.3e} s  stress {stress / 1e6:8.3f} MPa  "
                f"broken {row['broken']:>6d}  {info}")
        if self._progress is not None:
            desc = f"{self.kind}: {'post-peak' if post_peak else 'to the peak'}"
            self._progress.update(self._task, completed=frac, description=desc,
                                  info=f"{stress / 1e6:7.2f} MPa  broken {row['broken']:>5d}  {info}")
        if post_peak:  # a line each tenth of the way from the peak to the stop
            drop = 1.0 - row["axial_stress"] / peak
            plain_due = drop >= self._next_drop
            if plain_due:
                self._next_drop = drop + (1.0 - self.stop) / 10.0
        else:
            plain_due = frac >= self._next_plain
            if plain_due:
                self._next_plain = frac + 1.0 / PLAIN_LINES
        if plain_due:
            log.info(line)
            if self.show and self._progress is None:
                sys.stderr.write(line + "\n")
                sys.stderr.flush()

    def end(self, msg: str, warnings=()):
        if self._timer is not None:
            self._timer.cancel()
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        for w in warnings:
            self.say(f"warning: {w}", logging.WARNING)
        self.say(msg)
        self.close()

    def close(self):
        if self._timer is not None:
            self._timer.cancel()
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        if self._handler is not None:
            log.removeHandler(self._handler)
            self._handler.close()
            self._handler = None
