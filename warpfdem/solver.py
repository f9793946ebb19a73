"""The explicit solver: time step, the step loop (CUDA-graph captured), blow-up detection, energies."""
from __future__ import annotations

import math
import time
import types
import weakref
from collections import defaultdict

import numpy as np
import warp as wp

from warpfdem.kernels import kernels_for
from warpfdem.kernels.step import STATUS_NONFINITE, STATUS_NO_STEP, W_CONTACT, W_DAMP, W_EXT, W_JOINT

from .device import PhaseTimer
from .errors import BlowUpError, ConfigError, TimeStepError
from .timestep import DEFAULT_SAFETY, critical_time_step

#: Kinetic energy above this multiple of the energy put into the system counts as a blow-up.
RUNAWAY_ENERGY_FACTOR = 10.0
#: On the CPU the steps are captured and replayed by default up to this many triangles (use_graphs).
CPU_GRAPH_TRIANGLES = 2000


class Solver:
    """Advances a State of a Model with explicit central differences.

    time_step: requested dt [s]; 0 or None = automatic (safety * critical step).
    safety: fraction of the critical step used by the automatic choice.
    nodal_damping: mass-proportional damping alpha [1/s] (force -alpha m v), optional;
        the element viscous stress (material.damping) is the default damping.
    track_work: accumulate the work of every force group each step (energy balance).
    graph_steps: steps captured per graph launch.
    use_graphs: capture the steps into graphs and replay them; None = on CUDA, and on the CPU
        for models of at most CPU_GRAPH_TRIANGLES triangles (Warp >= 1.19 replays a CPU capture
        without packing the launches' arguments again, which is most of a tiny mesh's step;
        on larger meshes the replayed kernels were no faster, and slower in one fractured
        2e4 sample: studies/bench_core/README.md (tiny meshes)). False launches every kernel
        every step.
    allow_unstable_time_step: test-only override that accepts dt above the limit.
    contact: False (no contact), True, or a dict of warpfdem.contact.Contact options
        (buffer [m], capacity). Only triangles with a free edge take part.
    deterministic: two runs on the same CUDA device give bit-identical results: contact
        and load forces are summed in a fixed order (gathers, sorted couple list) instead
        of by float atomics; slower. The CPU is deterministic in both modes (same results).
    profile: wait for the device at the end of every phase, so that `phase_seconds` (host
        wall time per phase: steps, contact, checks, callback) attributes device time to
        the phase that launched it. Without it the phases are timed all the same, but device
        work shows up in whichever phase next reads from the device.
    control: the Control whose prescribed velocities the steps read (None = model.control());
        a driver changes them in place through `solver.control` between steps.

    Ownership: the Solver owns dt (passed to the contact per call), its captured graphs and
    the per-step scratch (corner forces); it pulls `contact.generation` before each chunk to
    know when its graphs must be recaptured.
    """

    def __init__(self, model, time_step: float | None = None, safety: float = DEFAULT_SAFETY,
                 nodal_damping: float = 0.0, track_work: bool = True, graph_steps: int = 50,
                 allow_unstable_time_step: bool = False, use_graphs: bool | None = None, contact=False,
                 deterministic: bool = False, profile: bool = False, control=None):
        if not (0 < safety <= 1):
            raise ConfigError(f"solver.time_step_safety = {safety!r}: must be in (0, 1]")
        if not (nodal_damping >= 0 and math.isfinite(nodal_damping)):
            raise ConfigError(f"solver.nodal_damping = {nodal_damping!r}: must be >= 0 [1/s]")
        self.model = model
        if control is not None and control.model is not model:
            raise ConfigError("this Control belongs to another Model")
        self.control = model.control() if control is None else control
        self.k = kernels_for(model.scalar)
        self.timer = PhaseTimer(model.device, profile)  # shared with the contact (its parts of "contact")
        self.force_hooks = []  # callables(state) that launch kernels adding into state.f_contact
        self.contact = None
        self.deterministic = bool(deterministic)
        if contact and self.deterministic:
            # its fixed-order sums need per-slot buffers that finalize() did not count
            from .memory import check as check_memory

            check_memory(model.layout, model.device, model.precision, contact=True, deterministic=True)
        if contact:
            from .contact import Contact

            self.contact = Contact(model, deterministic=self.deterministic, timer=self.timer,
                                   **(contact if isinstance(contact, dict) else {}))
            self.force_hooks.append(self._contact_forces)
        p_n = self.contact.max_normal_penalty if self.contact else 0.0
        self.dt_critical, self.limiting_node = critical_time_step(model.layout, contact_penalty=p_n)
        self.safety = safety
        if time_step:
            if not (time_step > 0 and math.isfinite(time_step)):
                raise TimeStepError(f"solver.time_step = {time_step!r}: must be > 0 [s]")
            if time_step > self.dt_critical and not allow_unstable_time_step:
                raise TimeStepError(
                    f"solver.time_step = {time_step:.4g} s exceeds the stable limit {self.dt_critical:.4g} s "
                    f"(set time_step = 0 for the automatic {safety * self.dt_critical:.4g} s)")
            self.dt = float(time_step)
        else:
            self.dt = safety * self.dt_critical
        self.nodal_damping = float(nodal_damping)
        self.track_work = bool(track_work)
        self.graph_steps = int(graph_steps)
        if use_graphs is None:
            use_graphs = model.device.is_cuda or model.n_triangles <= CPU_GRAPH_TRIANGLES
        self.use_graphs = bool(use_graphs)
        self._graphs = {}
        self._graph_generation = None  # contact.generation when the graphs in _graphs were captured
        self._views = weakref.WeakKeyDictionary()  # state -> its scalar views (see _scalar_views)
        self._per_state = weakref.WeakKeyDictionary()  # state -> its kernels' argument structs (_arguments)
        self._params, self._params_key = None, None  # see _step_params
        self._bc, self._bc_of = None, None  # see _node_bc
        self._mesh, self._mesh_of = None, None  # see _split_mesh
        self.profile = self.timer.profile
        self.phase_seconds = self.timer.seconds  # [s] host wall time per phase (see profile)
        # chunks, short_chunks (< graph_steps), graph_captures, graph_replays (chunks run by
        # replaying a captured graph)
        self.counters = defaultdict(int)
        self._interval_energies = None  # (state, energies) of the run loop's current interval
        self._scratch_arrays = None  # see _scratch
        # the continuous triangles' corner forces: written and read within each step, so one
        # pair serves every State this solver steps
        n = max(3 * model.n_continuous, 1)
        with wp.ScopedDevice(model.device):
            self.corner_elastic = wp.zeros(n, dtype=model.vec)
            self.corner_viscous = wp.zeros(n, dtype=model.vec)

    def _phase_end(self, phase, t0):
        """Add the time since t0 to `phase` (after waiting for the device when profiling); returns now."""
        return self.timer.end(phase, t0)

    # --- the step -------------------------------------------------------------------------
    def _contact_forces(self, st):
        self.contact.launch(st, self.dt)

    def _launch_step(self, st):
        """One step's launches: joint law, loads, force hooks (contact), element forces and
        integration, clock (what a captured graph replays)."""
        m, k, dev = self.model, self.k, self.model.device
        chunked = not dev.is_cuda  # the CPU runs the chunked (SIMD) forms of the two big kernels
        a = self._arguments(st)
        if m.n_joints:
            self._launch_joint_forces(st, chunked)
        if m.n_loads:
            k.step.launch_loads(m, st, a.clock, dev, self.deterministic)
        for hook in self.force_hooks:
            hook(st)
        if m.n_continuous:
            k.step.launch_corner_forces(m, st, self.corner_elastic, self.corner_viscous, dev)
        if m.n_split:
            self._launch_split_step(st, chunked)
        if m.n_shared_nodes:
            k.step.launch_shared_node_step(m, self.corner_elastic, self.corner_viscous, a.state, self._node_bc(),
                                           a.clock, self._step_params(), dev)
        k.step.launch_clock(a.clock, self.dt, dev)

    def _launch_joint_forces(self, st, chunked):
        """joint_forces (one thread per joint), or its chunked SIMD form (the same results)."""
        a = self._arguments(st)
        self.k.joints.launch_joint_forces(a.joints, self.model.n_joints, self.model.device,
                                          a.joint_views if chunked else None)

    def _launch_split_step(self, st, chunked):
        """split_step (one thread per triangle), or its chunked SIMD form (the same results)."""
        a = self._arguments(st)
        self.k.step.launch_split_step(self._split_mesh(), a.state, self._node_bc(), a.clock, self._step_params(),
                                      self.model.device, a.split_views if chunked else None)

    def _step_params(self):
        """The step kernels' StepParams, remade only when dt, damping, gravity or the flags change."""
        m = self.model
        key = (self.dt, self.nodal_damping, tuple(m.gravity), self.track_work, bool(self.force_hooks))
        if self._params_key != key:
            self._params = self.k.step.step_params(self.dt, m.gravity, self.nodal_damping, self.track_work,
                                                   bool(self.force_hooks))
            self._params_key = key
        return self._params

    def _split_mesh(self):
        """The SplitMesh of the model with the Control's triangle flags (remade if the Control's array is another)."""
        if self._mesh_of is not self.control.tri_info:
            self._mesh = self.k.step.split_mesh(self.model, self.control)
            self._mesh_of = self.control.tri_info
        return self._mesh

    def _node_bc(self):
        """The NodeBC of the model and the Control's prescribed velocities (remade if the Control's arrays are others)."""
        arrays = (self.control.node_bc, self.control.node_bc_vel)
        if self._bc_of is None or any(a is not b for a, b in zip(arrays, self._bc_of)):
            self._bc = self.k.step.node_bc(self.model, self.control)
            self._bc_of = arrays
        return self._bc

    def _arguments(self, st):
        """The argument structs of a State's step kernels (state arrays, clock, joint step and
        the CPU's one-component views), made once per State: captured launches keep them."""
        a = self._per_state.get(st)
        if a is None:
            m, k = self.model, self.k
            views = self._scalar_views(st)
            a = self._per_state[st] = types.SimpleNamespace(
                state=k.step.step_state(st), clock=k.step.clock(st), joints=k.joints.joint_step(m, st),
                split_views=k.step.split_views(views), joint_views=k.joints.joint_views(views, m.n_joints))
        return a

    def _scalar_views(self, st):
        """One-component views (1-D, the same memory) of the arrays that the CPU's chunked
        kernels read in their SIMD loops, by name; made once per State."""
        views = self._views.get(st)
        if views is None:
            m = self.model
            flat = lambda a, t=m.scalar: a.view(t).flatten()  # noqa: E731
            views = self._views[st] = dict(
                X=flat(m.X), u=flat(st.u), v=flat(st.v), f_contact=flat(st.f_contact),
                joint_force=flat(st.joint_force), mat=flat(m.mat), joint_edge=flat(m.joint_edge),
                joint_ends=flat(m.joint_ends, wp.int32), joint_props=flat(m.joint_props), damage=flat(st.damage))
        return views

    def invalidate_graphs(self):
        """Forget captured graphs (after re-allocating arrays a graph refers to)."""
        self._graphs.clear()
        self._views.clear()
        self._per_state.clear()
        self._interval_energies = None

    def _forget_stale_graphs(self):
        """Forget the captured graphs if the contact changed what they captured since (a launch
        size, a re-allocated array: its generation moved)."""
        generation = self.contact.generation if self.contact is not None else 0
        if generation != self._graph_generation:
            self._graphs.clear()
            self._graph_generation = generation

    def state_dict(self) -> dict:
        """The solver's part of a checkpoint: the time step [s]."""
        return {"dt": self.dt}

    def load_state_dict(self, d: dict):
        """Restore dt; captured graphs baked the old one in, so they go."""
        self.dt = float(d["dt"])
        self.invalidate_graphs()

    def step(self, state, steps: int = 1):
        """Advance `steps` steps on the device (no blow-up check).

        Steps run in chunks of `graph_steps` (one CUDA-graph launch each on CUDA).
        Between chunks, contact (if any) updates its active set and couples and sizes the
        next chunk so no node can outrun the Verlet buffer: the only host reads, a few
        numbers.
        """
        if state.model is not self.model:
            raise ConfigError("this State belongs to another Model")
        self._prepare(state)
        self._interval_energies = None
        done = 0
        t = time.perf_counter()
        while done < steps:
            n = min(self.graph_steps, steps - done)
            if self.contact is not None:
                # fast fragments: shorter chunks, so that couples are re-detected in time
                n = self.contact.plan_chunk(state, n, self.dt)
                t = self._phase_end("contact", t)
            if self.use_graphs:
                self._forget_stale_graphs()
                if n < self.graph_steps:
                    # a short chunk (fast fragments) replays the graph of the largest power of
                    # two that fits: a few graphs serve every length, no step runs uncaptured
                    n = 1 << (n.bit_length() - 1)
                key = (id(state), n)
                graph = self._graphs.get(key)
                if graph is None:
                    with wp.ScopedCapture(device=self.model.device) as cap:
                        for _ in range(n):
                            self._launch_step(state)
                    graph = self._graphs[key] = cap.graph
                    self.counters["graph_captures"] += 1
                wp.capture_launch(graph)
                self.counters["graph_replays"] += 1
            else:
                for _ in range(n):
                    self._launch_step(state)
            self.counters["chunks"] += 1
            if n < self.graph_steps:
                self.counters["short_chunks"] += 1
            t = self._phase_end("steps", t)
            done += n

    def _prepare(self, state):
        if state.initial_energy is None:
            e = self._stored_energies(state)
            state.initial_energy = e["kinetic"] + e["elastic"] + e["joint_elastic"]
            state.initial_joint_energy = e["joint_elastic"]

    def check(self, state):
        """Raise BlowUpError if any node went non-finite or ran away (one host read)."""
        s = state.status.numpy()
        if s[1] == STATUS_NO_STEP:
            return
        step, where = int(s[1]), int(s[2])
        t = step * self.dt
        X = self.model.layout.X
        if where >= 0:
            place = f"triangle {where} near ({X[3 * where][0]:.4g}, {X[3 * where][1]:.4g}) m"
        else:
            n = -1 - where
            place = f"node {n} at ({X[n][0]:.4g}, {X[n][1]:.4g}) m"
        what = "non-finite displacement or velocity" if s[0] == STATUS_NONFINITE else \
            "a node moved more than half its element in one step"
        raise BlowUpError(
            f"the simulation became unstable at step {step} (t = {t:.6g} s): {what} in {place}; "
            f"time step {self.dt:.4g} s, stable limit {self.dt_critical:.4g} s",
            step=step, time=t, triangle=where, position=None)

    def run(self, state, steps: int, interval: int = 1000, callback=None):
        """Advance `steps` steps, checking for blow-up and calling callback(state) every `interval` steps.

        The callback returns False to stop, an int (not a bool) to set the next interval
        [steps], or anything else to go on as before.
        """
        done = 0
        while done < steps:
            n = min(interval, steps - done)
            self.step(state, n)
            done += n
            t = time.perf_counter()
            self.check(state)
            if self.track_work:
                self._check_runaway(state)
            t = self._phase_end("checks", t)
            if callback is not None:
                go_on = callback(state)
                self._phase_end("callback", t)
                if go_on is False:
                    break
                if type(go_on) is int and go_on > 0:
                    interval = go_on
        return state

    def reaction(self, state, nodes) -> np.ndarray:
        """Total reaction force [N/m] on the given prescribed nodes (what a load cell on them reads)."""
        return state.reaction.numpy()[np.asarray(nodes)].astype(np.float64).sum(0)

    def latest_energies(self, state) -> dict:
        """energies(state), reusing the ones the run loop's runaway check computed this interval
        (the callback of Solver.run measures at the same step: half the host reads)."""
        cached = self._interval_energies
        if cached is not None and cached[0] is state:
            return dict(cached[1])
        return self.energies(state)

    def _check_runaway(self, state):
        e = self.energies(state)
        self._interval_energies = (state, dict(e))  # valid until the next step() call
        budget = abs(e["initial"]) + abs(e["external_work"]) + abs(e["elastic"]) + abs(e["joint_elastic"])
        if e["kinetic"] > RUNAWAY_ENERGY_FACTOR * budget and e["kinetic"] > 0:
            step = state.step
            raise BlowUpError(
                f"the simulation became unstable by step {step} (t = {state.time:.6g} s): kinetic energy "
                f"{e['kinetic']:.4g} J/m exceeds {RUNAWAY_ENERGY_FACTOR:g}x the energy supplied "
                f"({budget:.4g} J/m); time step {self.dt:.4g} s, stable limit {self.dt_critical:.4g} s",
                step=step, time=state.time)

    # --- measurements (output intervals only) -------------------------------------------
    def triangle_fields(self, state, u=None):
        """(stress (m, 3) [Pa] as xx, yy, xy, elastic energy (m,) [J/m]) of every triangle (host arrays)."""
        stress, energy = self._launch_triangle_fields(state.u if u is None else u)
        return stress.numpy().astype(np.float64), energy.numpy().copy()  # copies: the scratch is reused

    def _launch_triangle_fields(self, u):
        """Stress and energy of every triangle into the solver's scratch arrays (device, no host read)."""
        m, sc = self.model, self._scratch()
        wp.launch(self.k.fields.triangle_fields, m.n_triangles, device=m.device, inputs=[
            m.X, u, m.tri_nodes, m.tri_material, m.tri_rigid, m.mat, sc["stress"], sc["tri_energy"]])
        return sc["stress"], sc["tri_energy"]

    def _scratch(self):
        """Arrays the output-interval measurements reuse (allocated once)."""
        if self._scratch_arrays is None:
            m = self.model
            with wp.ScopedDevice(m.device):
                self._scratch_arrays = dict(
                    u_mid=wp.zeros_like(m.X), node_energy=wp.zeros(m.n_nodes, dtype=wp.float64),
                    joint_energy=wp.zeros(max(m.n_joints, 1), dtype=wp.float64),
                    stress=wp.zeros(m.n_triangles, dtype=wp.types.vector(3, m.scalar)),
                    tri_energy=wp.zeros(m.n_triangles, dtype=wp.float64),
                    sums=wp.zeros(3, dtype=wp.float64), work_sum=wp.zeros(1, dtype=wp.vec4d))
        return self._scratch_arrays

    def _stored_energies(self, state):
        """Kinetic energy at v^{n+1/2} with the stored energies at u^{n+1/2}.

        Pairing the half-step velocity with the mid-step displacement makes the measured
        total second-order accurate in dt (KE(v^{n+1/2}) + U(u^{n+1}) oscillates at first order).
        Summed on the device: one host read of three numbers (the per-element arrays of a
        1e6-triangle model are tens of MB).
        """
        m, sc = self.model, self._scratch()
        dev = m.device
        u_mid, sums = sc["u_mid"], sc["sums"]
        wp.launch(self.k.fields.midstep_displacement, m.n_nodes, device=dev,
                  inputs=[state.u, state.v, m.scalar(self.dt), u_mid])
        wp.launch(self.k.fields.kinetic_energy, m.n_nodes, device=dev, inputs=[state.v, m.mass, sc["node_energy"]])
        wp.utils.array_sum(sc["node_energy"], out=sums[0:1])
        _, e_tri = self._launch_triangle_fields(u_mid)
        wp.utils.array_sum(e_tri, out=sums[1:2])
        sums[2:3].zero_()
        if m.n_joints:
            ej = sc["joint_energy"]
            wp.launch(self.k.joints.joint_energy, m.n_joints, device=dev, inputs=[
                m.joint_edge, u_mid, m.joint_ends, m.joint_prop, m.joint_props, state.damage, state.joint_state, ej])
            wp.utils.array_sum(ej[: m.n_joints], out=sums[2:3])
        kinetic, elastic, joint = (float(x) for x in sums.numpy())
        return {"kinetic": kinetic, "elastic": elastic, "joint_elastic": joint}

    def _work_totals(self, state) -> np.ndarray:
        """The four work totals [J/m] (W_EXT, W_JOINT, W_DAMP, W_CONTACT), summed on the device."""
        if not self.model.n_work_slots:
            return np.zeros(4)
        out = self._scratch()["work_sum"]
        wp.utils.array_sum(state.work[: self.model.n_work_slots], out=out)
        return out.numpy()[0].astype(np.float64)

    def energies(self, state) -> dict:
        """Energy accounting [J/m]: stored, dissipated, external work, and the balance error.

        balance = initial + external_work - (kinetic + elastic + joint work + damping + contact)
        where joint work = joint_elastic + fracture (the energy the joints held at the start
        plus the work done on them since; fracture = the part no longer recoverable).
        contact_created > 0 flags energy put in by contact (contact work below the friction
        loss), which the balance cannot show. Kinetic energy counts every node, prescribed ones too
        (the work of their reactions, in external_work, includes accelerating them).
        """
        e = self._stored_energies(state)
        w = self._work_totals(state)
        e["external_work"] = float(w[W_EXT])
        e0_joint = getattr(state, "initial_joint_energy", 0.0)
        # joints hold what they held at the start plus the work done on them since
        e["joint_work"] = float(w[W_JOINT]) + e0_joint
        e["fracture"] = e["joint_work"] - e["joint_elastic"]
        e["damping"] = float(w[W_DAMP])
        e["contact_work"] = float(w[W_CONTACT])
        e["friction"] = self.contact.friction_dissipation() if self.contact else 0.0
        e["contact_elastic"] = e["contact_work"] - e["friction"]
        # a penalty can only give back what it took: contact work below the friction loss
        # means contact created energy (which the balance, which takes its sign, cannot show)
        e["contact_created"] = max(0.0, -e["contact_elastic"])
        e["initial"] = state.initial_energy if state.initial_energy is not None else 0.0
        total_in = e["initial"] + e["external_work"]
        total_out = e["kinetic"] + e["elastic"] + e["joint_work"] + e["damping"] + e["contact_work"]
        e["balance"] = total_in - total_out
        scale = max(abs(e["initial"]), abs(e["external_work"]), e["kinetic"] + e["elastic"] + e["joint_elastic"], 1e-300)
        e["balance_error"] = abs(e["balance"]) / scale
        return e
