"""The contact broad phase: the couples of triangles that may touch before the next re-detection (spec section 5).

:class:`BroadPhase` keeps the active set (triangles with a free edge), a spatial hash grid
and a Verlet buffer over a Model; the narrow phase and the couple forces are
:class:`warpfdem.contact.Contact`'s. The kernels are ``warpfdem.kernels.contact_broad``;
its module docstring gives the exact pair criterion::

    |c_i - c_j| <= r_i + r_j + buffer

(c: current centroid, r: bounding radius about it, both at the detection), valid until
some node has travelled more than buffer/2 since the detection.

:func:`brute_force_couples` is the O(N^2) numpy reference with the same criterion and
exclusions, for tests. The topology helpers read the Model's Layout.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import warp as wp

from warpfdem.kernels.contact_broad import make_broad_phase

from .errors import ConfigError
from .layout import KIND_SPLIT
from .state import restore_array


@functools.lru_cache(maxsize=None)
def broad_phase_kernels(scalar):
    """The broad-phase kernels for wp.float32 or wp.float64 (created once per type)."""
    if scalar not in (wp.float32, wp.float64):
        raise ValueError(f"unsupported scalar type {scalar}")
    return make_broad_phase(scalar)


# ----------------------------------------------------------------- topology helpers

def triangle_groups(model) -> np.ndarray:
    """Exclusion group per triangle: -1 for split (breakable) triangles, else the body id.

    Triangles of one rigid or continuous (unbreakable) body share a group: they form one
    finite-element mesh and never contact each other.
    """
    h = model.layout
    return np.where(h.tri_kind == KIND_SPLIT, -1, h.tri_body).astype(np.int32)


def active_triangles(model, joint_state=None) -> np.ndarray:
    """Boolean mask of the triangles with at least one free edge (mesh boundary or broken joint).

    joint_state: host array (n_joints,) of the State's joint_state (0 intact, > 0 broken);
    None = all joints intact.
    """
    h = model.layout
    mask = np.zeros(model.n_triangles, bool)
    mask[h.free_edges[:, 0]] = True
    if model.n_joints and joint_state is not None:
        broken = np.asarray(joint_state)[: model.n_joints] != 0
        je = h.joint_edges
        mask[je[broken, 0]] = True
        mask[je[broken, 2]] = True
    return mask


def joint_pairs(model) -> np.ndarray:
    """(k, 2) sorted triangle pairs that share a joint (intact or broken: the joint handles them)."""
    if not model.n_joints:
        return np.zeros((0, 2), np.int64)
    return np.sort(model.layout.joint_edges[:, [0, 2]].astype(np.int64), axis=1)


def triangle_vertices(model, u) -> np.ndarray:
    """Current vertex coordinates (m, 3, 2) float64 of every triangle; u: host (n_nodes, 2)."""
    x = model.layout.X + np.asarray(u, dtype=np.float64)
    return x[model.layout.tri_nodes]


def brute_force_couples(X_current_triangles, active, radius_buffer, group=None, excluded_pairs=None) -> np.ndarray:
    """O(N^2) reference broad phase: the couples (i, j), i < j, the device search must find.

    X_current_triangles: (m, 3, 2) current vertex coordinates [m]; active: boolean mask
    (m,) or index array of the triangles that take part; radius_buffer: the Verlet
    buffer [m]. Criterion: |c_i - c_j| <= r_i + r_j + buffer (c centroid, r largest
    centroid-vertex distance), compared squared. Exclusions: group[i] == group[j] >= 0
    (same unbreakable body), and the pairs listed in excluded_pairs (k, 2) (shared intact
    joints). Returns a sorted (k, 2) int64 array.
    """
    P = np.asarray(X_current_triangles, dtype=np.float64)
    m = len(P)
    act = np.asarray(active)
    idx = np.nonzero(act)[0] if act.dtype == bool else np.unique(act.astype(np.int64))
    if len(idx) < 2:
        return np.zeros((0, 2), np.int64)
    c = (P[idx, 0] + P[idx, 1] + P[idx, 2]) / 3.0
    r = np.sqrt(((P[idx] - c[:, None, :]) ** 2).sum(-1)).max(1)
    dx = c[:, None, 0] - c[None, :, 0]
    dy = c[:, None, 1] - c[None, :, 1]
    reach = r[:, None] + r[None, :] + float(radius_buffer)
    ok = dx * dx + dy * dy <= reach * reach
    ok &= np.triu(np.ones_like(ok), 1)  # idx is ascending: i < j
    if group is not None:
        g = np.asarray(group)[idx]
        ok &= ~((g[:, None] == g[None, :]) & (g[:, None] >= 0))
    a, b = np.nonzero(ok)
    pairs = np.stack([idx[a], idx[b]], 1).astype(np.int64)
    if excluded_pairs is not None and len(excluded_pairs) and len(pairs):
        ex = np.sort(np.asarray(excluded_pairs, dtype=np.int64).reshape(-1, 2), axis=1)
        keep = ~np.isin(pairs[:, 0] * m + pairs[:, 1], ex[:, 0] * m + ex[:, 1])
        pairs = pairs[keep]
    return _sorted_unique(pairs)


def _sorted_unique(pairs) -> np.ndarray:
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return np.unique(pairs, axis=0) if len(pairs) else pairs


def bucket_lanes(n: int, smallest: int, largest: int) -> int:
    """n rounded up to a power of two, at least `smallest`, at most `largest` (and >= 1): launch
    sizes that change a captured graph only when n crosses a power of two."""
    n = max(int(n), int(smallest), 1)
    return min(1 << (n - 1).bit_length(), max(int(largest), 1))


# ----------------------------------------------------------------------- broad phase

class BroadPhase:
    """Spatial-hash broad phase with a Verlet buffer over the active triangles of a Model.

    buffer: Verlet buffer [m] (None = 0.25 x the median bounding radius of the
        triangles). Larger: more couples, fewer re-detections.
    capacity: initial size of the couple list (None = 4 x the number of triangles);
        grown on overflow by :meth:`detect`.

    Device arrays (allocated once, reused by every detection):
      ``active`` (int32, first n_active entries valid): triangle ids of the active set;
      ``points`` (vec3 of the model's float type, z = 0) and ``radius``: centroid and
      bounding radius per active slot at the last detection; ``r_max`` (1): the largest;
      ``couples`` (vec2i, ``capacity``): triangle pairs (i < j) of the last detection,
      the first ``min(count[0], capacity)`` valid, in no particular order on CUDA;
      ``count`` (int32, 1): couples found (> capacity after an overflow);
      ``u_ref``: displacements at the last detection; ``max_travel`` (1): largest node
      travel since; ``redetect`` (int32, 1): 1 when a re-detection is due (buffer used
      up, active set changed, or never detected).

    Graph capture: :meth:`launch_detection` and :meth:`check_travel` only launch kernels
    and build the grid (no host reads, no allocation), so they can be captured, e.g.
    ``check_travel`` every step and, on the CPU, ``wp.capture_if(bp.redetect, ...)`` around
    ``launch_detection`` (on CUDA a conditional body with the grid's build does not instantiate:
    tests/test_broad_phase.py::test_graph_capture). What a capture bakes in and must be recaptured after it
    changes: the couple array and ``capacity``
    (they change when :meth:`detect` or :meth:`grow_if_needed` grows the list), and
    the travel check's launch size (the active nodes' count rounded up to a power of two:
    :meth:`update_active` changes it only when the count crosses one). ``generation`` counts
    those changes: whoever captures compares it with its value at the capture (the Solver
    does, through ``Contact.generation``). The overflow count is only read by :meth:`detect` /
    :meth:`grow_if_needed`: under capture, call ``grow_if_needed`` at output intervals.
    """

    #: device arrays of its state_dict (the hash grid is rebuilt at every detection)
    ARRAYS = ("couple_list", "count", "u_ref", "max_travel", "max_speed", "redetect", "r_max", "points", "radius",
              "active", "active_nodes")

    def __init__(self, model, buffer: float | None = None, capacity: int | None = None):
        self.model = model
        self.device = model.device
        self.scalar = model.scalar
        self.k = broad_phase_kernels(model.scalar)
        h = model.layout
        n_tri = model.n_triangles
        P = h.X[h.tri_nodes]
        r_ref = np.sqrt(((P - P.mean(1, keepdims=True)) ** 2).sum(-1)).max(1)
        if buffer is None:
            buffer = 0.25 * float(np.median(r_ref))
        if not (buffer >= 0 and math.isfinite(buffer)):
            raise ConfigError(f"contact buffer = {buffer!r}: must be finite and >= 0 [m]")
        self.buffer = float(buffer)
        if capacity is None:
            capacity = 4 * n_tri
        capacity = int(capacity)
        if capacity < 1:
            raise ConfigError(f"contact couple capacity = {capacity!r}: must be >= 1")
        self.capacity = capacity
        self.generation = 0
        self.n_active = 0
        self.cell = 1.0
        self._active_known = False  # update_active has run (or a state_dict with an active set was loaded)
        self._active_nodes_count = 0
        self._travel_lanes = 0  # node_travel's launch size (_resize_travel_check)

        # static exclusion data: group per triangle, edge neighbours through joints
        nbr_tri = np.full((n_tri, 3), -1, np.int32)
        if model.n_joints:
            je = h.joint_edges
            nbr_tri[je[:, 0], je[:, 1]] = je[:, 2]
            nbr_tri[je[:, 2], je[:, 3]] = je[:, 0]
        self._groups = triangle_groups(model)
        S, V = model.scalar, model.vec
        dim = int(min(1024, max(4, math.ceil(math.sqrt(max(n_tri, 1))))))
        with wp.ScopedDevice(self.device):
            self.tri_group = wp.array(self._groups, dtype=wp.int32)
            self.nbr_tri = wp.array(nbr_tri, dtype=wp.vec3i)
            self.active = wp.zeros(max(n_tri, 1), dtype=wp.int32)
            self.active_nodes = wp.zeros(max(model.n_nodes, 1), dtype=wp.int32)
            self.points = wp.zeros(max(n_tri, 1), dtype=self.k.vec3)
            self.radius = wp.zeros(max(n_tri, 1), dtype=S)
            self.r_max = wp.zeros(1, dtype=S)
            self.couple_list = wp.zeros(capacity, dtype=wp.vec2i)
            self.count = wp.zeros(1, dtype=wp.int32)
            self.u_ref = wp.zeros(max(model.n_nodes, 1), dtype=V)
            self.max_travel = wp.zeros(1, dtype=S)
            self.max_speed = wp.zeros(1, dtype=S)
            self.redetect = wp.array(np.array([1], np.int32), dtype=wp.int32)
            # the active set's device bookkeeping (update_active): masks and their exclusive scans,
            # each joint's broken flag at the last update, and the counts read back in one go
            free = np.zeros(max(n_tri, 1), np.int32)
            free[:n_tri] = active_triangles(model)  # the triangles with a mesh-boundary edge
            self._free_mask = wp.array(free, dtype=wp.int32)
            self._tri_mask = wp.zeros(max(n_tri, 1), dtype=wp.int32)
            self._tri_prev = wp.zeros(max(n_tri, 1), dtype=wp.int32)
            self._tri_offsets = wp.zeros(max(n_tri, 1), dtype=wp.int32)
            self._node_mask = wp.zeros(max(model.n_nodes, 1), dtype=wp.int32)
            self._node_offsets = wp.zeros(max(model.n_nodes, 1), dtype=wp.int32)
            jt = h.joint_edges[:, [0, 2]] if model.n_joints else np.zeros((1, 2), np.int32)
            self._joint_tris = wp.array(np.ascontiguousarray(jt, np.int32), dtype=wp.vec2i)
            self._broken_prev = wp.zeros(max(model.n_joints, 1), dtype=wp.int32)
            self._active_counts = wp.zeros(4, dtype=wp.int32)  # joints changed, triangles changed, n_active, nodes
            self._active_r = wp.zeros(1, dtype=wp.float64)
            self._active_read = wp.zeros(5, dtype=wp.float64)
            self.grid = wp.HashGrid(dim, dim, 1, device=self.device, dtype=S)
        self.grid.reserve(max(n_tri, 1))
        self.detections = 0  # couple detections run so far
        self._listed = 0  # valid couples after the last detect() (its one read of the counter)

    # --- bookkeeping --------------------------------------------------------------------
    def _changed(self):
        self.generation += 1

    def state_dict(self) -> dict:
        """Host copies of the couple list, the Verlet reference and the active set, with the
        list's capacity, the buffer [m], the grid cell [m] and the active counts (checkpoints)."""
        d = {k: getattr(self, k).numpy().copy() for k in self.ARRAYS}
        d.update(capacity=self.capacity, buffer=self.buffer, n_active=self.n_active, cell=self.cell,
                 active_nodes_count=self._active_nodes_count,
                 active_mask=self.active_mask() if self._active_known else None,
                 broken=(self._broken_prev.numpy()[: self.model.n_joints] != 0) if self._active_known else None)
        return d

    def load_state_dict(self, d: dict):
        """Restore a state_dict of a broad phase of the same scene and buffer; re-allocates the
        couple list if its capacity differs (``generation`` + 1 in any case)."""
        if d["buffer"] != self.buffer:
            raise ConfigError(f"contact buffer {d['buffer']} m, the solver's {self.buffer} m")
        if int(d["capacity"]) != self.capacity:
            self.capacity = int(d["capacity"])
            with wp.ScopedDevice(self.device):
                self.couple_list = wp.zeros(self.capacity, dtype=wp.vec2i)
        for k in self.ARRAYS:
            restore_array(getattr(self, k), d[k], f"broad phase {k}")
        self.n_active = int(d["n_active"])
        self._listed = min(int(np.asarray(d["count"]).reshape(-1)[0]), self.capacity)
        self._active_nodes_count = int(d["active_nodes_count"])
        self.cell = float(d["cell"])
        self._active_known = d["active_mask"] is not None
        mask = np.zeros(len(self._tri_prev), np.int32)
        broken = np.zeros(len(self._broken_prev), np.int32)
        if self._active_known:
            mask[: self.model.n_triangles] = np.asarray(d["active_mask"], bool)
        if d["broken"] is not None:
            broken[: self.model.n_joints] = np.asarray(d["broken"], bool)
        self._tri_prev.assign(mask)
        self._broken_prev.assign(broken)
        self._resize_travel_check()
        self._changed()  # launch sizes and the couple array may differ: recapture

    def update_active(self, state) -> bool:
        """Recompute the active set from state.joint_state on the device (one small host read); True if a
        re-detection is due.

        Call at output intervals (joints break during the run). Any newly broken joint
        sets the re-detection flag, also when both its triangles were active already: then
        the detection finds the same couples (find_couples never lists a pair that shares a
        joint, intact or broken: joint_contact handles its faces), a spare one kept so that
        results stay as they were (1 of the BD example's 18 breakage detections). A change of the
        active set resets the grid cell width to 2 x (r_max + buffer) of the current configuration
        (r_max of the active triangles, in float64); where it changes the travel
        check's launch size (``generation`` + 1), captured graphs must be recaptured.
        """
        changed_joints, changed_tris, n_active, n_nodes, r = self._launch_active(state)
        first = not self._active_known
        new_breaks = first or changed_joints > 0
        if not first and changed_tris == 0:
            if new_breaks:
                self.redetect.fill_(1)
            return new_breaks
        self._active_known = True
        self.n_active = n_active
        self._active_nodes_count = n_nodes
        if n_active:
            cell = 2.0 * (r + self.buffer)
            self.cell = cell if cell > 0 and math.isfinite(cell) else 1.0
        self.redetect.fill_(1)
        self._resize_travel_check()
        return True

    def _launch_active(self, state):
        """The active set from state.joint_state on the device, into ``active`` (ascending ids, padded
        with 0) and ``active_nodes`` (ascending, padded with the first): (joints whose broken flag
        changed, triangles that changed, n_active, active nodes, the largest bounding radius [m]) in
        one host read. The same set as :func:`active_triangles` with the nodes np.unique would give;
        the arrays are rewritten (with the same values) when nothing changed."""
        k, dev, m = self.k, self.device, self.model
        c = self._active_counts
        c.zero_()
        self._active_r.zero_()
        wp.copy(self._tri_mask, self._free_mask)
        if m.n_joints:
            wp.launch(k.mark_broken, m.n_joints, device=dev, inputs=[
                state.joint_state, self._joint_tris, self._broken_prev, self._tri_mask, c])
        wp.utils.array_scan(self._tri_mask, self._tri_offsets, inclusive=False)
        wp.launch(k.compact_mask, len(self._tri_mask), device=dev, inputs=[
            self._tri_mask, self._tri_offsets, self._tri_prev, self.active, c, 1, 2])
        self._node_mask.zero_()
        if m.n_triangles:
            wp.launch(k.mark_nodes, m.n_triangles, device=dev, inputs=[self._tri_mask, m.tri_nodes, self._node_mask])
            wp.launch(k.active_radius, m.n_triangles, device=dev, inputs=[
                m.X, state.u, m.tri_nodes, self._tri_mask, self._active_r])
        wp.utils.array_scan(self._node_mask, self._node_offsets, inclusive=False)
        wp.launch(k.compact_mask, len(self._node_mask), device=dev, inputs=[
            self._node_mask, self._node_offsets, self._node_mask, self.active_nodes, c, -1, 3])
        wp.launch(k.pad_ids, len(self.active_nodes), device=dev, inputs=[self.active_nodes, c, 3])
        wp.launch(k.pack_active, 1, device=dev, inputs=[c, self._active_r, self._active_read])
        v = self._active_read.numpy()
        return int(v[0]), int(v[1]), int(v[2]), int(v[3]), float(v[4])

    def forget_active(self):
        """The next :meth:`update_active` recomputes the active set as if for the first time
        (cell width and launch sizes included)."""
        self._active_known = False

    @property
    def has_active_set(self) -> bool:
        """Whether the active set was computed (by update_active or a loaded state_dict)."""
        return self._active_known

    def _resize_travel_check(self):
        """The travel check's launch size for the current active nodes: a power of two, so a
        growing active set (each breakage event) changes the captured step only when it
        crosses one (the lab-scale UCS recaptured its graphs at nearly every event before)."""
        lanes = bucket_lanes(self._active_nodes_count, 1, len(self.active_nodes)) if self._active_nodes_count else 0
        if lanes != self._travel_lanes:
            self._travel_lanes = lanes
            self._changed()

    def active_mask(self) -> np.ndarray:
        """Boolean mask (n_triangles,) of the current active set (host copy)."""
        if not self._active_known:
            return np.zeros(self.model.n_triangles, bool)
        return self._tri_prev.numpy()[: self.model.n_triangles] != 0

    # --- detection ----------------------------------------------------------------------
    def launch_detection(self, state):
        """Detect couples on the device without host reads (graph-capturable).

        Bounds -> grid build -> couple query; snapshots u for the travel check and
        clears the re-detection flag. count[0] > capacity afterwards means overflow:
        the list is incomplete until :meth:`grow_if_needed` / :meth:`detect` runs.
        """
        k, dev, n = self.k, self.device, self.n_active
        self.detections += 1
        self.count.zero_()
        self.r_max.zero_()
        if n:
            wp.launch(k.triangle_bounds, n, device=dev, inputs=[
                self.model.X, state.u, self.model.tri_nodes, self.active, self.points, self.radius, self.r_max])
            self._points_view = self.points[:n]
            self.grid.build(self._points_view, self.cell)
            self._launch_query(state)
        wp.copy(self.u_ref, state.u)
        self.max_travel.zero_()
        self.redetect.zero_()

    def _launch_query(self, state):
        wp.launch(self.k.find_couples, self.n_active, device=self.device, inputs=[
            self.grid.id, self.points, self.radius, self.active, self.r_max, self.scalar(self.buffer),
            self.tri_group, self.nbr_tri, self.couple_list, self.count,
            self.capacity])

    def detect(self, state) -> int:
        """Re-detect the couples now; returns their number (one host read of the counter).

        Computes the active set first if it was never computed. On overflow the couple
        list grows (x1.5, or to 1.25 x the needed count if more) and the query is re-run,
        so the list is always complete on return.
        """
        if not self._active_known:
            self.update_active(state)
        self.launch_detection(state)
        self.grow_if_needed(state)
        return self._listed  # the counter as grow_if_needed read it (a re-run query finds as many)

    def grow_if_needed(self, state) -> bool:
        """Read the counter; if the last detection overflowed, grow the list and re-run the query.

        Returns True if it grew (captured graphs referring to the old list are invalid:
        ``generation`` + 1). The grid and bounds of the last detection
        are reused, so `state` must not have stepped since (else call :meth:`detect`).
        """
        needed = int(self.count.numpy()[0])
        self._listed = min(needed, self.capacity)
        if needed <= self.capacity:
            return False
        self.capacity = max(math.ceil(1.5 * self.capacity), math.ceil(1.25 * needed))
        with wp.ScopedDevice(self.device):
            self.couple_list = wp.zeros(self.capacity, dtype=wp.vec2i)
        self.count.zero_()
        self._launch_query(state)
        self._listed = needed
        self._changed()
        return True

    @property
    def travel_lanes(self) -> int:
        """Threads of the travel check (the active nodes rounded up to a power of two; 0 before
        the active set is known): check_travel's launch, or that range of Contact's one-pass launch."""
        return self._travel_lanes

    @property
    def listed(self) -> int:
        """Valid entries of the couple list after the last :meth:`detect` (or a loaded state_dict),
        as its read of the counter said (no host read)."""
        return self._listed

    @property
    def n_couples(self) -> int:
        """Valid entries of the couple list, min(count[0], capacity) (one host read)."""
        return min(int(self.count.numpy()[0]), self.capacity)

    # --- Verlet buffer ------------------------------------------------------------------
    def check_travel(self, state):
        """Launch the travel check of the active nodes (no host read; graph-capturable).

        Sets ``redetect[0] = 1`` once some node has moved more than buffer/2 since the
        last detection, and raises ``max_travel[0]`` to the largest travel.
        """
        if self._travel_lanes:
            wp.launch(self.k.node_travel, self._travel_lanes, device=self.device, inputs=[
                state.u, self.u_ref, state.v, self.active_nodes, self.scalar(self.buffer), self.max_travel,
                self.max_speed, self.redetect])

    def steps_for(self, travel: float, speed: float, dt: float, limit: int) -> int:
        """Steps that can run before the Verlet buffer may be used up: from the largest travel
        since the detection and the largest speed seen over the last chunk,
        (buffer/2 - travel) / (speed dt) with a margin of 2 for acceleration within the
        chunk; at least 1, at most `limit`."""
        room = 0.5 * self.buffer - travel
        if speed <= 0.0:
            return limit
        return int(max(1, min(limit, 0.5 * room / (speed * dt))))

    def needs_redetection(self) -> bool:
        """Host read of the re-detection flag."""
        return bool(self.redetect.numpy()[0])

    def update(self, state) -> bool:
        """Travel check, then :meth:`detect` if the flag is set; True if it re-detected."""
        self.check_travel(state)
        if self.needs_redetection():
            self.detect(state)
            return True
        return False

    # --- results (host) -----------------------------------------------------------------
    def raw_couples(self) -> np.ndarray:
        """(n_couples, 2) int array of the device list as stored (device order)."""
        n = int(self.count.numpy()[0])
        return self.couple_list.numpy()[: min(n, self.capacity)].astype(np.int64)

    def couples(self) -> np.ndarray:
        """(k, 2) int64 triangle pairs (i < j) of the last detection, sorted and unique."""
        return _sorted_unique(self.raw_couples())

    def reference_couples(self, state) -> np.ndarray:
        """:func:`brute_force_couples` for the same model, state and buffer (host, O(N^2))."""
        js = state.joint_state.numpy() if self.model.n_joints else None
        return brute_force_couples(
            triangle_vertices(self.model, state.u.numpy()), active_triangles(self.model, js), self.buffer,
            group=self._groups, excluded_pairs=joint_pairs(self.model))
