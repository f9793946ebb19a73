"""Host side of contact: the couple forces' launches, slip histories and re-detection (spec section 5).

:class:`Contact` owns a :class:`~warpfdem.broad_phase.BroadPhase` (the couples that may
touch) and turns each couple into nodal forces with the narrow phase
(``warpfdem.kernels.contact_geometry``, ``warpfdem.kernels.contact_forces``); the
per-material contact tables it uploads come from the Layout (warpfdem.layout).
"""
from __future__ import annotations

import functools
import time

import warp as wp

from warpfdem.kernels.contact_forces import FRICTION_SLOTS

from .broad_phase import BroadPhase, bucket_lanes
from .device import PhaseTimer
from .errors import ConfigError
from .layout import contact_table, corner_vertices, joint_face_constants
from .state import restore_array, same_total


# ------------------------------------------------------------------- contact forces

#: fewest threads of the fast couple-force launches on CUDA (see Contact._size_launch)
CONTACT_MIN_LANES = 1024


def contact_lanes(n_couples: int, capacity: int, cuda: bool) -> int:
    """Threads of the fast couple-force launches (contact_forces, or screen_couples and
    touching_couples): on CUDA the listed count rounded up to a power of two (at least
    CONTACT_MIN_LANES, at most the list's capacity); 1 on the CPU."""
    if not cuda:
        return 1
    return bucket_lanes(n_couples, CONTACT_MIN_LANES, capacity)


#: listed couples from which the fast mode on CUDA screens the list first and integrates only
#: the overlapping couples (screen_couples + touching_couples) instead of one fused pass
#: (contact_forces). H100, fractured bench scenes (studies/bench_core/split_vs_fused.py): 6.5e6
#: couples 1.43 ms split against 2.77 ms fused, 6.5e5 couples 242 us against 260 us, 1.9e5
#: couples 87.6 us against 88.0 us, 6.4e4 couples 44.4 us against 37.7 us; the lab-scale UCS's
#: ~3 000 couples 16.7 us against 10.1 us (there one lane's chain of dependent loads and
#: divisions is the time, and the split adds a second one).
SPLIT_MIN_COUPLES = 1 << 18


def split_contact(n_couples: int, cuda: bool) -> bool:
    """Whether the fast couple forces run as screen + integrals (True) or fused (False)."""
    return bool(cuda) and int(n_couples) >= SPLIT_MIN_COUPLES


@functools.lru_cache(maxsize=None)
def contact_force_kernels(scalar, fast_math=False):
    from warpfdem.kernels.contact_forces import make_contact_forces

    return make_contact_forces(scalar, fast_math)


class Contact:
    """Contact of the active triangles: broad phase, normal force, Coulomb friction with history.

    Per step (on the device, captured with the step): the Verlet travel check, then one
    thread per couple computing the pair's normal and friction forces into
    state.f_contact, and one per broken joint for the contact of its two faces (pairs
    that share a joint never enter the broad phase). Between chunks of steps (`refresh`, a few host reads): the active
    set grows when joints broke (the joint kernel raises state.joint_broke), and the
    couples are re-detected when the Verlet buffer is used up; the slip history of
    every couple that persists is carried over by its key (i * n_triangles + j).

    deterministic: bit-identical reruns on CUDA. Each couple and broken joint writes its
    nodal forces and friction work to its own slots, and every node sums its slots in a
    fixed (ascending) order through per-node lists rebuilt at each detection, instead of
    float atomics; on CUDA the couple list is sorted by key after each detection (the
    broad phase's atomic slot counter leaves it in launch order). The CPU gives the same
    results in both modes (there the sums are formed in the order the atomics form them).
    sort_couples: sort the couple list after detection (None = deterministic on CUDA).
    breakage_chunks: chunks a breakage may wait for its triangles to join the contact (>= 1;
    1 = at the next chunk, as spec section 5 reads). Post-peak a joint breaks in nearly every
    chunk, and each join re-detects the whole model; with N > 1 the joins of up to N chunks
    are taken in one re-detection (at most N - 1 chunks late, or at once when the Verlet
    buffer is used up). What waits is only the new triangles' couples with triangles they
    share no joint with: a broken joint's own two faces touch through joint_contact from the
    step it breaks. Measured on the peaks in studies/lab_ucs/README.md.
    timer: where :meth:`plan_chunk` times its parts (the Solver's PhaseTimer; default its own):
    "contact/flags" (travel check and the flags' read, which waits for the chunk before),
    "contact/active" (the active set after breakage, built on the device), "contact/detect" (re-detection).

    The time step is the caller's (the Solver's): :meth:`launch` and :meth:`plan_chunk` take
    it. ``generation`` counts the changes after which a captured step must be recaptured
    (launch sizes, re-allocated arrays; the broad phase's included): the Solver compares it
    with the value at its captures.
    """

    #: device arrays of its state_dict, besides the broad phase's (keys, order and sorted_slip
    #: are scratch of a re-detection)
    ARRAYS = ("slip", "joint_slip", "friction_work")

    def __init__(self, model, buffer: float | None = None, capacity: int | None = None,
                 deterministic: bool = False, sort_couples: bool | None = None, timer: PhaseTimer | None = None,
                 breakage_chunks: int = 1):
        self.model = model
        if isinstance(breakage_chunks, bool) or not isinstance(breakage_chunks, int) or breakage_chunks < 1:
            raise ConfigError(f"contact breakage_chunks = {breakage_chunks!r}: must be an integer >= 1 [chunks]")
        self.breakage_chunks = breakage_chunks
        self._chunks_since_detection = 0  # chunks planned since the last re-detection
        # the parts of a chunk's contact work ("contact/flags", "/active", "/detect"): the Solver's
        # timer, so they sit beside its "contact" phase that holds them
        self.timer = PhaseTimer(model.device) if timer is None else timer
        self._generation = 0  # this object's part of `generation`
        self.deterministic = bool(deterministic)
        self.sort_couples = self.deterministic and model.device.is_cuda if sort_couples is None else bool(sort_couples)
        # friction-work sum lanes: one on the CPU (the atomics' order), a block's worth on CUDA
        self.lanes = 256 if model.device.is_cuda else 1
        self._lists_stale = True
        self.bp = BroadPhase(model, buffer=buffer, capacity=capacity)
        # CUDA: the fast mode's kernels with fast math (approximate division and square root in
        # float32: H100, 1e6 fractured triangles, the integrals 22 % faster); the CPU keeps IEEE
        # arithmetic, where the fast mode equals the deterministic one bit for bit
        self.k = contact_force_kernels(model.scalar, model.device.is_cuda)
        self.max_normal_penalty = float(contact_table(model.layout)[:, 0].max())
        with wp.ScopedDevice(model.device):
            self.table = wp.array(contact_table(model.layout), dtype=model.scalar)
            # friction work [J/m] in FRICTION_SLOTS slots (their sum; the deterministic mode uses slot 0)
            self.friction_work = wp.zeros(FRICTION_SLOTS, dtype=wp.float64)
            self.joint_slip = wp.zeros(max(model.n_joints, 1), dtype=model.scalar)
            self.joint_edges = wp.array(model.layout.joint_edges.reshape(-1, 4), dtype=wp.vec4i)
            self.joint_constants = wp.array(joint_face_constants(model.layout).reshape(-1, 3),
                                            dtype=wp.types.vector(3, model.scalar))
            self.corner_vertex = wp.array(corner_vertices(model.layout), dtype=wp.vec3i)
            self.flags = wp.zeros(1, dtype=wp.vec4d)  # plan_chunk's packed read
        # threads of the couple-force launches: one per list slot until the first detection
        # sizes it (_size_launch); correct for any count, since the kernel strides
        self._lanes = self.bp.capacity if model.device.is_cuda else 1
        self._split = False  # screen + integrals instead of the fused pass (_size_launch)
        # the fast mode's step as one launch (contact_pass: travel check, couples, broken joints'
        # faces) where the couples take the fused pass: on CUDA each launch is a node in the step's
        # dependent chain; the CPU keeps the three launches, there the faster (the same sums either
        # way: test_contact; measured: studies/bench_contact/README.md (one pass))
        self.one_pass = model.device.is_cuda
        self._alloc_history()

    @property
    def generation(self) -> int:
        """Changes a captured step must be recaptured after (this object's and its broad phase's)."""
        return self._generation + self.bp.generation

    def state_dict(self) -> dict:
        """Host copies of the slip histories and the friction work, with the broad phase's state_dict."""
        d = {k: getattr(self, k).numpy().copy() for k in self.ARRAYS}
        d["broad_phase"] = self.bp.state_dict()
        d["chunks_since_detection"] = self._chunks_since_detection  # where a waiting breakage stands
        return d

    def load_state_dict(self, d: dict):
        """Restore a state_dict of a Contact of the same scene (``generation`` + 1)."""
        self.bp.load_state_dict(d["broad_phase"])
        if len(self.slip) != self.bp.capacity:
            self._alloc_history()
        for k in self.ARRAYS:
            values = d[k]
            if k == "friction_work" and values.shape != self.friction_work.shape:  # an older slot count
                values = same_total(values, self.friction_work.shape[0])
            restore_array(getattr(self, k), values, f"contact {k}")
        self._chunks_since_detection = int(d.get("chunks_since_detection", 0))  # 0: a checkpoint before it
        self.invalidate()
        self._size_launch()  # the couple-force launches, from the restored count
        self._generation += 1

    def _alloc_history(self):
        n = self.bp.capacity
        with wp.ScopedDevice(self.model.device):
            self.slip = wp.zeros(n, dtype=self.model.scalar)
            # the fast mode's couples that need force integrals this step (screen_couples)
            self.touching = wp.zeros(n, dtype=wp.int32)
            self.touch_count = wp.zeros(1, dtype=wp.int32)
            self.keys = wp.zeros(2 * n, dtype=wp.int64)
            self.order = wp.zeros(2 * n, dtype=wp.int32)
            self.sorted_slip = wp.zeros(n, dtype=self.model.scalar)
            if self.sort_couples:
                self.new_keys = wp.zeros(2 * n, dtype=wp.int64)
                self.new_order = wp.zeros(2 * n, dtype=wp.int32)
                self.sorted_couples = wp.zeros(n, dtype=wp.vec2i)
            if self.deterministic:
                slots = n + self.model.n_joints  # couples, then broken joints
                self.parts = wp.zeros(6 * slots, dtype=self.model.vec)
                self.friction_parts = wp.zeros(slots, dtype=wp.float64)
                self.friction_partial = wp.zeros(self.lanes, dtype=wp.float64)
                self.node_key = wp.zeros(12 * slots, dtype=wp.int32)  # radix sort needs 2x
                self.slot = wp.zeros(12 * slots, dtype=wp.int32)
                self.seg_start = wp.zeros(max(self.model.n_nodes, 1), dtype=wp.int32)
                self.seg_end = wp.zeros(max(self.model.n_nodes, 1), dtype=wp.int32)
        self._lists_stale = True
        self._generation += 1  # new arrays: a captured step refers to the old ones

    def launch(self, state, dt: float):
        """Per-step work (force hook of the Solver): travel check and couple forces; dt: the time step [s]."""
        m, k = self.model, self.k
        dt = m.scalar(dt)
        if self.one_pass and not self.deterministic and not self._split:
            k.launch_contact_pass(m, state, self, self._lanes, dt)  # travel, couples, joint faces: one launch
            return
        self.bp.check_travel(state)
        if self.deterministic:  # forces and friction work into slots, then fixed-order sums
            k.launch_parts(m, state, self, dt)
            self._launch_fixed_order_sums(state)
            return
        k.launch_couple_forces(m, state, self, self._lanes, dt, self._split)
        if m.n_joints:
            k.launch_joint_contact(m, state, self, dt)

    def _launch_fixed_order_sums(self, state):
        """Deterministic mode: each node's force slots and the friction work summed in a fixed order."""
        m, k, dev = self.model, self.k, self.model.device
        wp.launch(k.gather_contact, m.n_nodes, device=dev, inputs=[
            self.seg_start, self.seg_end, self.slot, self.parts, state.f_contact])
        wp.launch(k.friction_partials, self.lanes, device=dev, inputs=[
            self.friction_parts, self.bp.capacity + m.n_joints, self.lanes, self.friction_work, self.friction_partial])
        wp.launch(k.friction_total, 1, device=dev, inputs=[self.friction_partial, self.lanes, self.friction_work])

    def _build_node_lists(self):
        """Per node, its force slots in ascending order (deterministic mode; after each detection).

        Entries (node, slot) of every listed couple and every joint, sorted by node with a
        stable radix sort, so a node's slots stay ascending; then each node's range.
        """
        m, k, dev = self.model, self.k, self.model.device
        cap = self.bp.capacity
        n_entries = 6 * (cap + m.n_joints)
        wp.launch(k.contact_entries, n_entries, device=dev, inputs=[
            self.bp.couple_list, self.bp.count, m.tri_nodes, self.joint_edges, cap, m.n_nodes,
            self.node_key, self.slot])
        wp.utils.radix_sort_pairs(self.node_key, self.slot, n_entries)
        self.seg_start.zero_()
        self.seg_end.zero_()
        wp.launch(k.contact_segments, n_entries, device=dev, inputs=[
            self.node_key, n_entries, m.n_nodes, self.seg_start, self.seg_end])
        self._lists_stale = False

    def _sort_couples(self):
        """Put the couple list in key order (i * n_triangles + j): the order no longer depends on thread timing."""
        k, dev, n = self.k, self.model.device, self.bp.listed  # the slots past the count are never read
        if not n:
            return
        wp.launch(k.couple_keys, n, device=dev, inputs=[
            self.bp.couple_list, self.bp.count, wp.int64(self.model.n_triangles), self.new_keys, self.new_order])
        wp.utils.radix_sort_pairs(self.new_keys, self.new_order, n)
        wp.launch(k.permute_couples, n, device=dev, inputs=[
            self.new_order, self.bp.count, self.bp.couple_list, self.sorted_couples])
        wp.copy(self.bp.couple_list, self.sorted_couples, count=n)

    def invalidate(self):
        """The couple list was reloaded (a checkpoint): rebuild the per-node lists before the next chunk."""
        self._lists_stale = True

    def refresh(self, state) -> bool:
        """Between chunks: grow the active set after breakage, re-detect when due; True if it re-detected."""
        broke, redetect, travel, _ = self._read_flags(state)
        return self._refresh(state, broke, redetect, travel)[0]

    def rebuild(self, state):
        """Recompute the active set and re-detect now: what a breakage that grows the active set costs
        between chunks (`calibrate --dry-run --measure` times it)."""
        self.bp.forget_active()
        self.bp.update_active(state)
        self._redetect(state)
        self._chunks_since_detection = 0

    def plan_chunk(self, state, limit: int, dt: float) -> int:
        """Between chunks: refresh() and the steps of dt [s] the next chunk may take without
        outrunning the Verlet buffer (BroadPhase.steps_for), with one host read."""
        if not self.bp.has_active_set:
            self.refresh(state)  # the first chunk: the active set (whose nodes the travel check reads)
        t = time.perf_counter()
        self.bp.check_travel(state)  # the current speeds count (a body launched fast is seen now)
        broke, redetect, travel, speed = self._read_flags(state)
        self.bp.max_speed.zero_()
        self.timer.end("contact/flags", t)
        _, travel, joined = self._refresh(state, broke, redetect, travel)
        if joined:  # the active set may have grown: the new nodes' speeds count too (a second read)
            t = time.perf_counter()
            self.bp.check_travel(state)
            speed = max(speed, self._read_flags(state)[3])
            self.bp.max_speed.zero_()
            self.timer.end("contact/flags", t)
        return self.bp.steps_for(travel, speed, dt, limit)

    def _read_flags(self, state):
        """(a joint broke, re-detection due, largest travel [m], largest speed [m/s]).

        Packed into one small array on the device and read together: one round trip per
        chunk instead of four (each one drains the GPU's queue).
        """
        bp = self.bp
        wp.launch(self.k.chunk_flags, 1, device=self.model.device, inputs=[
            state.joint_broke, bp.redetect, bp.max_travel, bp.max_speed, self.flags])
        broke, redetect, travel, speed = (float(x) for x in self.flags.numpy()[0])
        return broke != 0, redetect != 0, travel, speed

    def _refresh(self, state, broke: bool, redetect: bool, travel: float):
        """Act on the flags: (re-detected, the travel since the current detection [m], the active
        set recomputed). A breakage waits while fewer than breakage_chunks chunks have passed since
        the last detection and the buffer holds (state.joint_broke stays raised meanwhile)."""
        first = not self.bp.has_active_set
        self._chunks_since_detection += 1
        joined = first or (broke and (redetect or self._chunks_since_detection >= self.breakage_chunks))
        if joined:
            t = time.perf_counter()
            state.joint_broke.zero_()
            redetect = self.bp.update_active(state) or redetect
            self.timer.end("contact/active", t)
        if first or redetect:
            t = time.perf_counter()
            self._redetect(state)
            self._chunks_since_detection = 0
            self.timer.end("contact/detect", t)
            return True, 0.0, joined
        if self.deterministic and self._lists_stale:
            self._build_node_lists()
        return False, travel, joined

    def _redetect(self, state):
        k, dev = self.k, self.model.device
        n_tri = wp.int64(self.model.n_triangles)
        cap_old, n_old = self.bp.capacity, self.bp.listed
        # sort the current couples' keys with their slip history: the listed ones only (the slots past
        # them would sort last as NO_KEY, and the search below never reaches them)
        if n_old:
            wp.launch(k.couple_keys, n_old, device=dev, inputs=[
                self.bp.couple_list, self.bp.count, n_tri, self.keys, self.order])
            wp.utils.radix_sort_pairs(self.keys, self.order, n_old)
            wp.launch(k.gather_history, n_old, device=dev, inputs=[self.order, self.slip, self.sorted_slip])
        old_keys, old_slip = self.keys, self.sorted_slip
        listed = self.bp.detect(state)
        if self.bp.capacity != cap_old:
            self._alloc_history()
        if self.sort_couples:
            self._sort_couples()
        wp.launch(k.restore_history, max(listed, 1), device=dev, inputs=[
            self.bp.couple_list, self.bp.count, n_tri, old_keys, n_old, old_slip, self.slip, self.corner_vertex])
        self._size_launch(listed)
        if self.deterministic:
            self._build_node_lists()

    def _size_launch(self, n_couples: int | None = None):
        """Threads of the fast couple-force launches, after a detection (the count changes only there).

        CUDA: the listed count rounded up to a power of two (one thread per couple, and a
        graph re-capture only when the bucket changes) rather than the list's capacity
        (sized for the worst case: 191 400 threads for ~3 000 couples at the lab-scale UCS).
        One thread per couple: striding fewer threads through 6.5e6 couples was 40 % slower
        on the H100. The kernel strides all the same, so fewer threads than couples stay
        correct. CPU: one thread walks the list in order (the same sums as one thread per
        couple). Also chooses the split or the fused pass (split_contact).
        """
        cuda = self.model.device.is_cuda
        n = self.bp.n_couples if n_couples is None else n_couples  # (a host read where not given)
        lanes = contact_lanes(n, self.bp.capacity, cuda)
        split = split_contact(n, cuda)
        if lanes != self._lanes or split != self._split:
            self._lanes, self._split = lanes, split
            self._generation += 1

    def friction_dissipation(self) -> float:
        """Energy dissipated by sliding friction so far [J/m]."""
        return float(self.friction_work.numpy().sum())
