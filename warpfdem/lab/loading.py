"""The platen speed programme of a lab test (test.loading).

"constant": the platens run at the quasi-static speed (test.platen_velocity, 0 = automatic)
from the end of the start ramp to the end of the test.

"two_speed": the platens run at test.fast_factor x that speed through the elastic stage and
slow down to it, over a smooth (cosine) ramp of SLOW_DOWN_TRANSITS P-wave transits, so
that they are at the quasi-static speed from test.quasi_static_from x the estimated peak
strain on. The slow-down starts at the row where the axial strain reaches the strain that
puts the end of the ramp there (known in advance: the platen gap is what the test
controls, and the peak-strain estimate is fitted in strain), or earlier, at the first row
where the specimen cracks (a joint broken, or measure.SOFTENING_ALERT of its joints softening: the
history refinement's trigger), whichever comes first: a specimen weaker than estimated is
slowed by its damage, not by the estimate. Everything from the damage onset to the
post-peak drop runs at the quasi-static speed, so the peak is measured as at constant speed.

The speed can only change at a history row (the Control's prescribed velocities are set in
the interval callback), so during the slow-down rows come at least every ramp /
RAMP_ROWS: the speed falls in RAMP_ROWS steps of at most pi/2 (fast_factor - 1) v /
RAMP_ROWS each (0.24 v at the default factor), whose stress waves rho c_p dv are about
0.2 % of the peak each in the UCS example (rho c_p v = 0.8 MPa), damped by the material's
viscosity; the measured peak and E (studies/loading_programme) show no trace. A run with a
fixed history interval (LabRun(interval=...), a batch checked against its single runs)
keeps it: the speed then changes only at those rows.
"""
from __future__ import annotations

import math

from .config import estimated_peak_strain, platen_velocity
from .measure import cracking

#: the slow-down ramp [P-wave transits of the loaded height]
SLOW_DOWN_TRANSITS = 5.0
#: rows (speed updates) over the slow-down ramp, at least
RAMP_ROWS = 20


class Programme:
    """One specimen's platen speed over its test: the speed at each row, and the rows' spacing."""

    def __init__(self, spec):
        cfg = spec.config
        t = cfg.test
        self.spec = spec
        self.slow = platen_velocity(cfg)  # [m/s] the quasi-static speed of each platen
        self.two_speed = t.loading == "two_speed"
        self.fast = self.slow * (t.fast_factor if self.two_speed else 1.0)
        self.ramp = SLOW_DOWN_TRANSITS * spec.transit_time()  # [s]
        # the axial strain the slow-down ramp covers, and where it starts so that it ends at quasi_static_from
        ramp_strain = (self.fast + self.slow) * self.ramp / spec.height
        self.slow_strain = t.quasi_static_from * estimated_peak_strain(cfg)  # [-] at the quasi-static speed from here
        self.switch_strain = max(0.0, self.slow_strain - ramp_strain) if self.two_speed else math.inf
        self.switch_time: float | None = None  # [s] when the slow-down began (None: still fast)
        self.switch_reason = ""
        self.switch_strain_measured: float | None = None
        self.current = self.fast

    @property
    def initial_velocity(self) -> float:
        """[m/s] the speed the model is built with (times the start ramp's amplitude)."""
        return self.fast

    def time_to_strain(self, strain: float) -> float:
        """[s] the estimated loading time (after the start ramp) to an axial strain, following the programme
        with its strain trigger (sizes the history intervals and the snapshot period)."""
        H = self.spec.height
        if strain <= self.switch_strain or not self.two_speed:
            return strain * H / (2.0 * self.fast)
        t = self.switch_strain * H / (2.0 * self.fast)
        ramp_strain = (self.fast + self.slow) * self.ramp / H
        if strain <= self.switch_strain + ramp_strain:  # a linear ramp's time is close enough for an estimate
            return t + (strain - self.switch_strain) * H / (self.fast + self.slow)
        return t + self.ramp + (strain - self.switch_strain - ramp_strain) * H / (2.0 * self.slow)

    def velocity_at(self, time: float) -> float:
        """[m/s] the programme's speed at `time` (after the trigger; the fast speed before it)."""
        if self.switch_time is None:
            return self.fast
        x = min(1.0, max(0.0, (time - self.switch_time) / self.ramp))
        return self.slow + (self.fast - self.slow) * 0.5 * (1.0 + math.cos(math.pi * x))

    def update(self, row: dict, n_joints: int) -> float | None:
        """At a history row: trigger the slow-down if due; the speed to prescribe from now, or None (unchanged)."""
        if not self.two_speed or self.current == self.slow:
            return None
        if self.switch_time is None:
            cracked = cracking(row, n_joints)
            if row["axial_strain"] >= self.switch_strain:
                self.switch_reason = "strain"
            elif cracked:
                self.switch_reason = "damage"
            else:
                return None
            self.switch_time = row["time"]
            self.switch_strain_measured = row["axial_strain"]
        v = self.velocity_at(row["time"])
        if v == self.current:
            return None
        self.current = v
        return v

    def max_interval_time(self) -> float | None:
        """[s] the longest time to the next row while the speed is ramping (None: no limit)."""
        if self.two_speed and self.switch_time is not None and self.current != self.slow:
            return self.ramp / RAMP_ROWS
        return None

    def summary(self) -> dict:
        """What the summary reports of the programme."""
        out = dict(loading="two_speed" if self.two_speed else "constant", quasi_static_velocity=self.slow)
        if self.two_speed:
            out.update(fast_velocity=self.fast, slow_down_ramp=self.ramp, planned_switch_strain=self.switch_strain,
                       quasi_static_from_strain=self.slow_strain, switch_time=self.switch_time,
                       switch_strain=self.switch_strain_measured,
                       switch_reason=self.switch_reason or None)
        return out

    def state_dict(self) -> dict:
        return dict(switch_time=self.switch_time, switch_reason=self.switch_reason, current=self.current,
                    switch_strain=self.switch_strain_measured)

    def load_state_dict(self, d: dict):
        self.switch_time, self.switch_reason, self.current = d["switch_time"], d["switch_reason"], d["current"]
        self.switch_strain_measured = d["switch_strain"]
