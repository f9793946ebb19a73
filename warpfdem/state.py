"""State: everything that changes during a run, on the model's device."""
from __future__ import annotations

import numpy as np
import warp as wp

from warpfdem.kernels.step import STATUS_NO_STEP


class State:
    """Displacements, velocities, forces, joint damage and the clock.

    u: displacement from the reference coordinates [m] (x = X + u, so float32 resolves
       joint openings ~1e-8 m); v: velocity [m/s] (at the half step after a step);
    damage: largest damage reached at the 3 integration points of each joint [-];
    joint_state: 0 intact, 1 broken in Mode I, 2 Mode II, 3 mixed; mode_ratio: Mode I
    share of the damage at breakage; joint_broke: 1 once a joint broke since the host
    last cleared it; work: accumulated (external, joint, damping,
    contact) work per slot [J/m], float64; reaction: force needed to keep prescribed
    velocities [N/m]; clock_time [s], clock_step; status: blow-up flag, step, where.
    """

    def __init__(self, model):
        self.model = model
        V, S = model.vec, model.scalar
        n, nj = model.n_nodes, model.n_joints
        with wp.ScopedDevice(model.device):
            self.u = wp.zeros(n, dtype=V)
            self.v = wp.zeros(n, dtype=V)
            self.f_ext = wp.zeros(n, dtype=V)
            self.f_contact = wp.zeros(n, dtype=V)
            self.reaction = wp.zeros(n, dtype=V)
            self.joint_force = wp.zeros(max(2 * nj, 1), dtype=V)
            self.damage = wp.zeros(max(nj, 1), dtype=wp.types.vector(3, S))
            self.joint_state = wp.zeros(max(nj, 1), dtype=wp.int32)
            self.mode_ratio = wp.zeros(max(nj, 1), dtype=S)
            self.joint_broke = wp.zeros(1, dtype=wp.int32)  # set by the joint kernel when any joint breaks
            self.work = wp.zeros(max(model.n_work_slots, 1), dtype=wp.vec4d)
            self.clock_time = wp.zeros(1, dtype=wp.float64)
            self.clock_step = wp.zeros(1, dtype=wp.int32)
            self.status = wp.array(np.array([0, STATUS_NO_STEP, -1, 0], np.int32), dtype=wp.int32)
        self.initial_energy = None  # kinetic + elastic + joint energy before the first step [J/m]
        self.initial_joint_energy = 0.0  # [J/m], part of initial_energy

    @property
    def time(self) -> float:
        """Simulated time [s] (reads the device)."""
        return float(self.clock_time.numpy()[0])

    @property
    def step(self) -> int:
        return int(self.clock_step.numpy()[0])

    def set_velocity(self, velocity, nodes=None):
        """Set nodal velocities [m/s] (all nodes, or the given node ids) before a run."""
        v = self.v.numpy()
        idx = slice(None) if nodes is None else np.asarray(nodes)
        v[idx] = np.asarray(velocity, dtype=v.dtype)
        self.v.assign(v)

    def set_displacement(self, displacement, nodes=None):
        """Set nodal displacements [m] before a run."""
        u = self.u.numpy()
        idx = slice(None) if nodes is None else np.asarray(nodes)
        u[idx] = np.asarray(displacement, dtype=u.dtype)
        self.u.assign(u)

    def positions(self) -> np.ndarray:
        """Current coordinates X + u [m] (host copy, float64)."""
        return self.model.host["X"] + self.u.numpy().astype(np.float64)
