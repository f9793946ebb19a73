"""Host side of contact: active set, couple-list capacity, Verlet bookkeeping (spec section 5).

The broad phase (:class:`BroadPhase`) lists the couples of triangles that may touch
before the next re-detection; the narrow phase (``warpfdem.kernels.contact_geometry``)
turns each couple into nodal forces. The kernels are ``warpfdem.kernels.contact_broad``;
its module docstring gives the exact pair criterion::

    |c_i - c_j| <= r_i + r_j + buffer

(c: current centroid, r: bounding radius about it, both at the detection), valid until
some node has travelled more than buffer/2 since the detection.

:func:`brute_force_couples` is the O(N^2) numpy reference with the same criterion and
exclusions, for tests.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import warp as wp

from warpfdem.kernels.contact_broad import make_broad_phase
from warpfdem.kernels.contact_forces import FRICTION_SLOTS
from warpfdem.kernels.joints import JP_PENALTY

from .errors import ConfigError
from .model import KIND_SPLIT
from .state import restore_array, same_total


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
    h = model.host
    return np.where(h["tri_kind"] == KIND_SPLIT, -1, h["tri_body"]).astype(np.int32)


def active_triangles(model, joint_state=None) -> np.ndarray:
    """Boolean mask of the triangles with at least one free edge (mesh boundary or broken joint).

    joint_state: host array (n_joints,) of the State's joint_state (0 intact, > 0 broken);
    None = all joints intact.
    """
    h = model.host
    mask = np.zeros(model.n_triangles, bool)
    mask[h["free_edges"][:, 0]] = True
    if model.n_joints and joint_state is not None:
        broken = np.asarray(joint_state)[: model.n_joints] != 0
        je = h["joint_edges"]
        mask[je[broken, 0]] = True
        mask[je[broken, 2]] = True
    return mask


def joint_pairs(model) -> np.ndarray:
    """(k, 2) sorted triangle pairs that share a joint (intact or broken: the joint handles them)."""
    if not model.n_joints:
        return np.zeros((0, 2), np.int64)
    return np.sort(model.host["joint_edges"][:, [0, 2]].astype(np.int64), axis=1)


def triangle_vertices(model, u) -> np.ndarray:
    """Current vertex coordinates (m, 3, 2) float64 of every triangle; u: host (n_nodes, 2)."""
    x = model.host["X"] + np.asarray(u, dtype=np.float64)
    return x[model.host["tri_nodes"]]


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
    ``check_travel`` every step and ``wp.capture_if(bp.redetect, ...)`` around
    ``launch_detection``. What a capture bakes in and must be recaptured after it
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
        h = model.host
        n_tri = model.n_triangles
        P = h["X"][h["tri_nodes"]]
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
        self._active_mask = None
        self._broken = None
        self._active_nodes_count = 0
        self._travel_lanes = 0  # node_travel's launch size (_resize_travel_check)

        # static exclusion data: group per triangle, edge neighbours through joints
        nbr_tri = np.full((n_tri, 3), -1, np.int32)
        if model.n_joints:
            je = h["joint_edges"]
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
            self.grid = wp.HashGrid(dim, dim, 1, device=self.device, dtype=S)
        self.grid.reserve(max(n_tri, 1))
        self.detections = 0  # couple detections run so far

    # --- bookkeeping --------------------------------------------------------------------
    def _changed(self):
        self.generation += 1

    def state_dict(self) -> dict:
        """Host copies of the couple list, the Verlet reference and the active set, with the
        list's capacity, the buffer [m], the grid cell [m] and the active counts (checkpoints)."""
        d = {k: getattr(self, k).numpy().copy() for k in self.ARRAYS}
        d.update(capacity=self.capacity, buffer=self.buffer, n_active=self.n_active, cell=self.cell,
                 active_nodes_count=self._active_nodes_count,
                 active_mask=None if self._active_mask is None else self._active_mask.copy(),
                 broken=None if self._broken is None else self._broken.copy())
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
        self._active_nodes_count = int(d["active_nodes_count"])
        self.cell = float(d["cell"])
        self._active_mask = None if d["active_mask"] is None else np.array(d["active_mask"])
        self._broken = None if d["broken"] is None else np.array(d["broken"])
        self._resize_travel_check()
        self._changed()  # launch sizes and the couple array may differ: recapture

    def update_active(self, state) -> bool:
        """Recompute the active set from state.joint_state (one host read); True if a re-detection is due.

        Call at output intervals (joints break during the run). Any newly broken joint
        sets the re-detection flag (its two triangles are no longer excluded, even when
        both were active already). A change of the active set resets the grid cell width to
        2 x (r_max + buffer) of the current configuration; where it changes the travel
        check's launch size (``generation`` + 1), captured graphs must be recaptured.
        """
        js = state.joint_state.numpy()[: self.model.n_joints] if self.model.n_joints else None
        broken = np.zeros(0, bool) if js is None else js != 0
        mask = active_triangles(self.model, js)
        new_breaks = self._broken is None or bool(np.any(broken != self._broken))
        self._broken = broken
        if self._active_mask is not None and np.array_equal(mask, self._active_mask):
            if new_breaks:
                self.redetect.fill_(1)
            return new_breaks
        self._active_mask = mask
        ids = np.nonzero(mask)[0].astype(np.int32)
        self.n_active = len(ids)
        tri_nodes = self.model.host["tri_nodes"]
        nodes = np.unique(tri_nodes[ids]).astype(np.int32)
        self._active_nodes_count = len(nodes)
        if len(ids):
            self.active.assign(np.concatenate([ids, np.zeros(len(self.active) - len(ids), np.int32)]))
            # padded with an active node: the travel check's lanes past the count (it launches
            # a power of two of them) repeat one, which changes no maximum
            an = np.full(len(self.active_nodes), nodes[0], np.int32)
            an[: len(nodes)] = nodes
            self.active_nodes.assign(an)
            P = state.positions()[tri_nodes[ids]]
            r = np.sqrt(((P - P.mean(1, keepdims=True)) ** 2).sum(-1)).max()
            cell = 2.0 * (float(r) + self.buffer)
            self.cell = cell if cell > 0 and math.isfinite(cell) else 1.0
        self.redetect.fill_(1)
        self._resize_travel_check()
        return True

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
        return np.zeros(self.model.n_triangles, bool) if self._active_mask is None else self._active_mask.copy()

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
        if self._active_mask is None:
            self.update_active(state)
        self.launch_detection(state)
        self.grow_if_needed(state)
        return self.n_couples

    def grow_if_needed(self, state) -> bool:
        """Read the counter; if the last detection overflowed, grow the list and re-run the query.

        Returns True if it grew (captured graphs referring to the old list are invalid:
        ``generation`` + 1). The grid and bounds of the last detection
        are reused, so `state` must not have stepped since (else call :meth:`detect`).
        """
        needed = int(self.count.numpy()[0])
        if needed <= self.capacity:
            return False
        self.capacity = max(math.ceil(1.5 * self.capacity), math.ceil(1.25 * needed))
        with wp.ScopedDevice(self.device):
            self.couple_list = wp.zeros(self.capacity, dtype=wp.vec2i)
        self.count.zero_()
        self._launch_query(state)
        self._changed()
        return True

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


def bucket_lanes(n: int, smallest: int, largest: int) -> int:
    """n rounded up to a power of two, at least `smallest`, at most `largest` (and >= 1): launch
    sizes that change a captured graph only when n crosses a power of two."""
    n = max(int(n), int(smallest), 1)
    return min(1 << (n - 1).bit_length(), max(int(largest), 1))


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


def contact_table(model) -> np.ndarray:
    """(n_materials, 3) p_n [Pa], p_t [Pa], tan(phi_f) [-] per material."""
    from warpfdem.kernels.contact_forces import CT_COLUMNS, CT_FRICTION, CT_NORMAL_PENALTY, CT_TANGENTIAL_PENALTY

    t = np.zeros((len(model.materials), CT_COLUMNS))
    for i, m in enumerate(model.materials):
        t[i, CT_NORMAL_PENALTY] = m.normal_contact_penalty
        t[i, CT_TANGENTIAL_PENALTY] = m.contact_tangential_penalty
        t[i, CT_FRICTION] = math.tan(math.radians(m.fracture_friction_deg))
    return t


def joint_face_constants(model) -> np.ndarray:
    """(n_joints, 3) p_n, p_t [Pa], tan(phi_f) for the contact of each broken joint's two faces.

    The distributed potential pushes two triangles whose shared edge (length L) overlaps
    by d with about p_n 3 d L (1/h_A + 1/h_B) (phi = 3 x distance / altitude near an
    edge, both roles), while the intact joint in compression pushes with p_f d. p_n is
    set so the two agree: without it the faces of a compressed joint that breaks would
    be pushed apart up to 12x harder than the joint held them, creating energy. p_t
    keeps its ratio to p_n; the friction angle is the pair's (weaker) phi_f.
    """
    from warpfdem.kernels.contact_forces import CT_FRICTION, CT_NORMAL_PENALTY, CT_TANGENTIAL_PENALTY

    h = model.host
    je = h["joint_edges"]
    if len(je) == 0:
        return np.zeros((0, 3))
    X = h["X"]
    jn = h["joint_nodes"]
    L = np.linalg.norm(X[jn[:, 1]] - X[jn[:, 0]], axis=1)
    area = h["tri_area"]
    alt_a = 2.0 * area[je[:, 0]] / L
    alt_b = 2.0 * area[je[:, 2]] / L
    pf = h["joint_props"][h["joint_prop"], JP_PENALTY]
    pn = pf / (3.0 * L * (1.0 / alt_a + 1.0 / alt_b))
    table = contact_table(model)
    ma, mb = h["tri_material"][je[:, 0]], h["tri_material"][je[:, 2]]
    ratio = np.maximum(table[ma, CT_TANGENTIAL_PENALTY] / table[ma, CT_NORMAL_PENALTY],
                       table[mb, CT_TANGENTIAL_PENALTY] / table[mb, CT_NORMAL_PENALTY])
    mu = np.minimum(table[ma, CT_FRICTION], table[mb, CT_FRICTION])
    return np.stack([pn, pn * ratio, mu], 1)


def corner_vertices(model) -> np.ndarray:
    """(n_triangles, 3) int32: the mesh vertex (unique over bodies) at each corner of a split
    triangle, -1 for continuous and rigid triangles (contact.bonded reads it)."""
    out = np.full((model.n_triangles, 3), -1, np.int32)
    ns = model.n_split
    if ns:
        org = model.host["origin"][: 3 * ns]
        _, vertex = np.unique(org, axis=0, return_inverse=True)
        out[:ns] = vertex.reshape(ns, 3)
    return out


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

    The time step is the caller's (the Solver's): :meth:`launch` and :meth:`plan_chunk` take
    it. ``generation`` counts the changes after which a captured step must be recaptured
    (launch sizes, re-allocated arrays; the broad phase's included): the Solver compares it
    with the value at its captures.
    """

    #: device arrays of its state_dict, besides the broad phase's (keys, order and sorted_slip
    #: are scratch of a re-detection)
    ARRAYS = ("slip", "joint_slip", "friction_work")

    def __init__(self, model, buffer: float | None = None, capacity: int | None = None,
                 deterministic: bool = False, sort_couples: bool | None = None):
        self.model = model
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
        self.max_normal_penalty = float(contact_table(model)[:, 0].max())
        with wp.ScopedDevice(model.device):
            self.table = wp.array(contact_table(model), dtype=model.scalar)
            # friction work [J/m] in FRICTION_SLOTS slots (their sum; the deterministic mode uses slot 0)
            self.friction_work = wp.zeros(FRICTION_SLOTS, dtype=wp.float64)
            self.joint_slip = wp.zeros(max(model.n_joints, 1), dtype=model.scalar)
            self.joint_edges = wp.array(model.host["joint_edges"].reshape(-1, 4), dtype=wp.vec4i)
            self.joint_constants = wp.array(joint_face_constants(model).reshape(-1, 3),
                                            dtype=wp.types.vector(3, model.scalar))
            self.corner_vertex = wp.array(corner_vertices(model), dtype=wp.vec3i)
            self.flags = wp.zeros(1, dtype=wp.vec4d)  # plan_chunk's packed read
        # threads of the couple-force launches: one per list slot until the first detection
        # sizes it (_size_launch); correct for any count, since the kernel strides
        self._lanes = self.bp.capacity if model.device.is_cuda else 1
        self._split = False  # screen + integrals instead of the fused pass (_size_launch)
        self._alloc_history()

    @property
    def generation(self) -> int:
        """Changes a captured step must be recaptured after (this object's and its broad phase's)."""
        return self._generation + self.bp.generation

    def state_dict(self) -> dict:
        """Host copies of the slip histories and the friction work, with the broad phase's state_dict."""
        d = {k: getattr(self, k).numpy().copy() for k in self.ARRAYS}
        d["broad_phase"] = self.bp.state_dict()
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
        self.bp.check_travel(state)
        m, k = self.model, self.k
        dt = m.scalar(dt)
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
        k, dev, cap = self.k, self.model.device, self.bp.capacity
        wp.launch(k.couple_keys, cap, device=dev, inputs=[
            self.bp.couple_list, self.bp.count, wp.int64(self.model.n_triangles), self.new_keys, self.new_order])
        wp.utils.radix_sort_pairs(self.new_keys, self.new_order, cap)
        wp.launch(k.permute_couples, cap, device=dev, inputs=[
            self.new_order, self.bp.count, self.bp.couple_list, self.sorted_couples])
        wp.copy(self.bp.couple_list, self.sorted_couples)

    def invalidate(self):
        """The couple list was reloaded (a checkpoint): rebuild the per-node lists before the next chunk."""
        self._lists_stale = True

    def refresh(self, state) -> bool:
        """Between chunks: grow the active set after breakage, re-detect when due; True if it re-detected."""
        broke, redetect, travel, _ = self._read_flags(state)
        return self._refresh(state, broke, redetect, travel)[0]

    def plan_chunk(self, state, limit: int, dt: float) -> int:
        """Between chunks: refresh() and the steps of dt [s] the next chunk may take without
        outrunning the Verlet buffer (BroadPhase.steps_for), with one host read."""
        if self.bp._active_mask is None:
            self.refresh(state)  # the first chunk: the active set (whose nodes the travel check reads)
        self.bp.check_travel(state)  # the current speeds count (a body launched fast is seen now)
        broke, redetect, travel, speed = self._read_flags(state)
        self.bp.max_speed.zero_()
        _, travel = self._refresh(state, broke, redetect, travel)
        if broke:  # the active set may have grown: the new nodes' speeds count too (a second read)
            self.bp.check_travel(state)
            speed = max(speed, self._read_flags(state)[3])
            self.bp.max_speed.zero_()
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
        """Act on the flags: (re-detected, the travel since the current detection [m])."""
        first = self.bp._active_mask is None
        if first or broke:
            state.joint_broke.zero_()
            redetect = self.bp.update_active(state) or redetect
        if first or redetect:
            self._redetect(state)
            return True, 0.0
        if self.deterministic and self._lists_stale:
            self._build_node_lists()
        return False, travel

    def _redetect(self, state):
        k, dev = self.k, self.model.device
        n_tri = wp.int64(self.model.n_triangles)
        n_old = self.bp.capacity
        # sort the current couples' keys with their slip history
        wp.launch(k.couple_keys, n_old, device=dev, inputs=[self.bp.couple_list, self.bp.count, n_tri, self.keys, self.order])
        wp.utils.radix_sort_pairs(self.keys, self.order, n_old)
        wp.launch(k.gather_history, n_old, device=dev, inputs=[self.order, self.slip, self.sorted_slip])
        old_keys, old_slip = self.keys, self.sorted_slip
        self.bp.detect(state)
        if self.bp.capacity != n_old:
            self._alloc_history()
        if self.sort_couples:
            self._sort_couples()
        wp.launch(k.restore_history, self.bp.capacity, device=dev, inputs=[
            self.bp.couple_list, self.bp.count, n_tri, old_keys, n_old, old_slip, self.slip, self.corner_vertex])
        self._size_launch()
        if self.deterministic:
            self._build_node_lists()

    def _size_launch(self):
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
        lanes = contact_lanes(self.bp.n_couples, self.bp.capacity, cuda)
        split = split_contact(self.bp.n_couples, cuda)
        if lanes != self._lanes or split != self._split:
            self._lanes, self._split = lanes, split
            self._generation += 1

    def friction_dissipation(self) -> float:
        """Energy dissipated by sliding friction so far [J/m]."""
        return float(self.friction_work.numpy().sum())
