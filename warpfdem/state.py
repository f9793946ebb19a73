"""What changes during a run, on the model's device: State (what the steps advance) and
Control (what a driver changes between steps); both give their part of a checkpoint as
`state_dict()` (numpy arrays and JSON-able values) and take it back with `load_state_dict`."""
from __future__ import annotations

import numpy as np
import warp as wp

from warpfdem.kernels.step import BC_X, BC_Y, STATUS_NO_STEP, TRI_HAS_BC

from .errors import ConfigError


def restore_array(dst, values, what: str):
    """Copy host `values` into the device array `dst` in place (captured graphs keep reading
    `dst`); refused, naming `what`, unless shape and dtype match."""
    values = np.asarray(values)
    have = dst.numpy()
    if have.shape != values.shape or have.dtype != values.dtype:
        raise ConfigError(f"{what} is {values.dtype}{values.shape}, the scene's is {have.dtype}{have.shape}")
    dst.assign(values)


def same_total(values, slots: int) -> np.ndarray:
    """An accumulator of another slot count (an older layout's: one friction-work slot, or a
    work slot per split triangle) as `slots` slots with the same total [J/m]."""
    values = np.asarray(values, np.float64)
    out = np.zeros((slots,) + values.shape[1:], np.float64)
    out[0] = values.sum(axis=0)
    return out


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

    #: the device arrays of a checkpoint: every one a step reads or accumulates
    ARRAYS = ("u", "v", "f_ext", "f_contact", "reaction", "joint_force", "damage", "joint_state", "mode_ratio",
              "joint_broke", "work", "clock_time", "clock_step", "status")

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

    def state_dict(self) -> dict:
        """Host copies of the dynamic arrays and the initial energies [J/m] (None before the first step)."""
        d = {k: getattr(self, k).numpy().copy() for k in self.ARRAYS}
        d["initial_energy"] = None if self.initial_energy is None else float(self.initial_energy)
        d["initial_joint_energy"] = float(self.initial_joint_energy)
        return d

    def load_state_dict(self, d: dict):
        """Restore a state_dict of a State of the same scene (arrays in place)."""
        for k in self.ARRAYS:
            values = d[k]
            if k == "work" and len(values) != len(self.work):  # an older slot layout
                values = same_total(values, self.work.shape[0])
            restore_array(getattr(self, k), values, f"state.{k}")
        self.initial_energy = d["initial_energy"]
        self.initial_joint_energy = d["initial_joint_energy"]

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
        return self.model.layout.X + self.u.numpy().astype(np.float64)


def bc_triangles(node_bc: np.ndarray, n_split: int) -> np.ndarray:
    """(n_split,) bool: the split triangles with a node that has a prescribed component (node_bc != 0);
    split triangle t owns nodes 3t..3t+2. Those read prescribed velocities in the step (TRI_HAS_BC)."""
    return (np.asarray(node_bc)[:3 * n_split].reshape(-1, 3) != 0).any(1)


class HostMirror:
    """Host copies of some of a State's arrays, read together: ``read(state)`` -> {name: numpy array}.

    On a CUDA device each ``array.numpy()`` is a synchronous copy through pageable memory (a
    wait per array, the bytes staged twice); here the copies go into pinned buffers allocated
    once, all queued before one wait. The returned arrays are views of those buffers, valid until
    the next read: copy what must outlive it. On the CPU the arrays are read in place (``numpy()``
    of a CPU array is a view already) and the same rule holds.
    """

    def __init__(self, state, names):
        self.names = tuple(names)
        self.device = state.model.device
        self._buf = None
        if self.device.is_cuda:
            self._buf = {k: wp.empty(getattr(state, k).shape, dtype=getattr(state, k).dtype, device="cpu",
                                     pinned=True) for k in self.names}

    def read(self, state) -> dict:
        if self._buf is None:
            return {k: getattr(state, k).numpy() for k in self.names}
        for k in self.names:
            wp.copy(self._buf[k], getattr(state, k))
        wp.synchronize_device(self.device)
        return {k: self._buf[k].numpy() for k in self.names}


class Control:
    """What a driver may change during a run: which components of a node are prescribed
    (``node_bc``, BC_X | BC_Y bits) and their velocity [m/s] (``node_bc_vel``, times their load
    programme's amplitude), and each split triangle's material and flags (``tri_info``: whether
    the step reads its nodes' prescribed velocities, TRI_HAS_BC), each the Model's as built at
    first. The Model stays as built; the step kernels read these. Change them in place
    (:meth:`prescribe_velocity`, :meth:`fix`): captured graphs keep reading the same arrays.
    """

    def __init__(self, model):
        self.model = model
        with wp.ScopedDevice(model.device):
            self.node_bc = wp.array(np.ascontiguousarray(model.layout.node_bc), dtype=wp.int32)
            self.node_bc_vel = wp.array(np.ascontiguousarray(model.layout.node_bc_vel), dtype=model.vec)
            self.tri_info = wp.clone(model.tri_info)

    def prescribe_velocity(self, nodes, velocity):
        """Set the prescribed velocity [m/s] of the given nodes (e.g. 0 to stop a platen)."""
        v = self.node_bc_vel.numpy()
        v[np.asarray(nodes)] = np.asarray(velocity, dtype=v.dtype)
        self.node_bc_vel.assign(v)

    def fix(self, nodes):
        """Hold the given nodes where they stand from the next step on (both components
        prescribed at 0 m/s; their split triangles now read prescribed velocities). Their kinetic
        energy leaves as the reactions' work, so the energy balance holds."""
        nodes = np.asarray(nodes, dtype=np.int64).reshape(-1)
        kind = self.node_bc.numpy()
        kind[nodes] |= BC_X | BC_Y
        self.node_bc.assign(kind)
        info = self.tri_info.numpy()
        info[bc_triangles(kind, self.model.n_split)] |= TRI_HAS_BC
        self.tri_info.assign(info)
        self.prescribe_velocity(nodes, 0.0)

    def state_dict(self) -> dict:
        return {"node_bc": self.node_bc.numpy().copy(), "node_bc_vel": self.node_bc_vel.numpy().copy(),
                "tri_info": self.tri_info.numpy().copy()}

    def load_state_dict(self, d: dict):
        for k in ("node_bc", "tri_info"):  # (checkpoints before Control.fix hold the velocities only)
            if k in d:
                restore_array(getattr(self, k), d[k], f"control.{k}")
        restore_array(self.node_bc_vel, d["node_bc_vel"], "control.node_bc_vel")
