"""FusedStepper: the fused split step (kernels/fused.py) driven over a Model and a State.

A study path for issue 20's target 2, not the Solver's: it steps models whose triangles are
all split (breakable), without loads, contact or shared nodes, i.e. the intact benchmark
scene (studies/bench_core/fused_step.py times it against the Solver's two-kernel step;
tests/test_fused_step.py holds the two to the same bits). What the Solver would need to use
it (u in two buffers through Contact, the checkpoint and the writers) is in
studies/bench_core/README.md.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from warpfdem.kernels.fused import make_fused

from .errors import ConfigError


class FusedStepper:
    """Steps `state` with the fused kernel, the prescribed velocities of `solver.control` and
    the solver's dt, damping and work flag (the solver itself is not stepped).

    Holds the second u and damage buffers; after `step(n)` the State's u, v and clock are
    the current ones (an odd n copies the last buffer back), its damage after `settle()`.
    """

    def __init__(self, solver, state, variant: str = "fused_step"):
        m = solver.model
        if m.n_continuous or m.n_shared_nodes or m.n_loads or solver.force_hooks:  # contact is a force hook
            raise ConfigError("the fused step covers split triangles without loads, contact or shared nodes only")
        self.model, self.solver, self.state = m, solver, state
        k = solver.k
        self.fused = make_fused(m.scalar)
        if variant not in self.fused.variants:
            raise ConfigError(f"fused variant = {variant!r}: one of {sorted(self.fused.variants)}")
        self.variant = variant
        dev = m.device
        with wp.ScopedDevice(dev):
            self.u_other = wp.clone(state.u)
            self.damage_other = wp.clone(state.damage)
            self.stale = wp.zeros(max(m.n_joints, 1), dtype=wp.uint8)
        self.mesh = k.step.split_mesh(m, solver.control)
        self.nbc = k.step.node_bc(m, solver.control)
        self.clk = k.step.clock(state)
        self.params = k.step.step_params(solver.dt, m.gravity, solver.nodal_damping, solver.track_work, False)
        # the two parities: step n reads buffer n % 2 and writes the other
        bufs_u, bufs_d = (state.u, self.u_other), (state.damage, self.damage_other)
        self._args = []
        for p in (0, 1):
            st = k.step.step_state(state)
            st.u = bufs_u[1 - p]
            a = k.joints.joint_step(m, state)
            a.u, a.damage = bufs_u[p], bufs_d[p]
            self._args.append((st, a, self.fused.fused_joints(bufs_d[1 - p], self.stale)))
        self._graph = None
        self._launched = False

    def _launch(self, p):
        self._launched = True
        st, a, fj = self._args[p]
        self.fused.launch_fused_step(self.mesh, st, a, fj, self.nbc, self.clk, self.params, self.model.device,
                                     self.variant)
        self.solver.k.step.launch_clock(self.clk, self.solver.dt, self.model.device)

    def _pair(self):
        """Two steps (parity 0 then 1): the buffers are back where they started."""
        self._launch(0)
        self._launch(1)

    def step(self, n: int, graph_pairs: int = 0):
        """Advance n steps; graph_pairs > 0 (CUDA): replay a captured graph of that many step
        pairs where it fits."""
        dev = self.model.device
        pairs, odd = divmod(int(n), 2)
        if graph_pairs and dev.is_cuda:
            if not self._launched and pairs:
                self._pair()  # outside the capture: loads the kernels' modules (a capture may not)
                pairs -= 1
            if pairs >= graph_pairs and (self._graph is None or self._graph[0] != graph_pairs):
                with wp.ScopedCapture(device=dev, force_module_load=False) as cap:
                    for _ in range(graph_pairs):
                        self._pair()
                self._graph = (graph_pairs, cap.graph)
            while pairs >= graph_pairs:
                wp.capture_launch(self._graph[1])
                pairs -= graph_pairs
        for _ in range(pairs):
            self._pair()
        if odd:
            self._launch(0)
            wp.copy(self.state.u, self.u_other)
            self.settle()

    def settle(self):
        """Make both damage buffers the current damage (the State's damage is current for the
        intact joints after an even number of steps, but may hold an older value for a joint
        that broke; the odd step's copy needs it everywhere)."""
        d = self.damage()
        self.state.damage.assign(d)
        self.damage_other.assign(d)
        self.stale.zero_()

    def damage(self) -> np.ndarray:
        """The current damage of every joint (the elementwise max of the two buffers: damage only grows)."""
        return np.maximum(self.state.damage.numpy(), self.damage_other.numpy())
