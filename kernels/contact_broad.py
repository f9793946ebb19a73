"""Contact broad phase: spatial hash of triangle centroids with a Verlet buffer (spec section 5).

Kernels only, generic over the float type through :func:`make_broad_phase`; the host
side (active set, couple-list capacity, Verlet bookkeeping) is ``warpfdem.broad_phase`` (BroadPhase).

Pair criterion
--------------
At a detection every active triangle i gets its current centroid ``c_i`` (of x = X + u)
and its bounding radius ``r_i = max_k |x_k - c_i|`` over its three vertices. The couple
(i, j) is kept iff

    |c_i - c_j| <= r_i + r_j + buffer                       (compared squared)

Why this is exact for the Verlet buffer: as long as no node has moved more than
buffer/2 since the detection (``2 * max_travel <= buffer``, checked by
:func:`node_travel`), every vertex of i lies in the disc (c_i, r_i + buffer/2), and so
does the triangle (it is the convex hull of its vertices, however it deforms). Two such
discs are disjoint when the inequality fails, so a pair that is not listed cannot touch
before the next re-detection.

Exclusions: i == j; a pair of the same non-breakable body (``tri_group[i] ==
tri_group[j] >= 0``: rigid and continuous bodies are one finite-element mesh each);
a pair that shares a joint, intact or broken (``nbr_tri[i][k] == j``): such a pair is
the joint's, and once broken its contact is computed per joint (contact_forces.joint_contact)
from the step it breaks, with no wait for a re-detection. Only active triangles (a free edge: mesh
boundary or broken joint) are inserted in the grid, so inactive ones never appear.

The grid holds the centroids in the model's precision (``wp.HashGrid(dtype=scalar)``,
Warp >= 1.19 supports float64 grids), so the same points serve for the exact distance
filter. Its cell width is a host constant fixed at (re)allocation; the query radius is
read from the device (``2 * r_max + buffer``, padded by 1e-3 relative so that rounding
in the cell coordinates cannot drop a point), so detection needs no host read and can
be graph-captured. Warp's query visits every physical cell at most once, so a point is
returned at most once per query and the couple list has no duplicates.
"""

import types

import warp as wp

#: Relative pad of the grid query radius over 2 * r_max + buffer (guards against rounding).
QUERY_PAD = 1.0e-3


def make_broad_phase(scalar):
    """Broad-phase kernels for one float type (wp.float32 or wp.float64)."""
    S = scalar
    V = wp.types.vector(2, S)
    V3 = wp.types.vector(3, S)

    @wp.kernel(enable_backward=False, module="unique")
    def triangle_bounds(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        active: wp.array(dtype=wp.int32),
        points: wp.array(dtype=V3),
        radius: wp.array(dtype=S),
        r_max: wp.array(dtype=S),
    ):
        """Per active triangle a (id active[a]): centroid (z = 0) into points[a], bounding radius into radius[a].

        r_max[0] must be zeroed before the launch; it receives the largest radius (atomic_max).
        """
        a = wp.tid()
        t = active[a]
        nd = tri_nodes[t]
        x0 = X[nd[0]] + u[nd[0]]
        x1 = X[nd[1]] + u[nd[1]]
        x2 = X[nd[2]] + u[nd[2]]
        c = (x0 + x1 + x2) / S(3.0)
        r = wp.max(wp.max(wp.length(x0 - c), wp.length(x1 - c)), wp.length(x2 - c))
        points[a] = V3(c[0], c[1], S(0.0))
        radius[a] = r
        if r > r_max[0]:  # read first: few threads need the (serialising) atomic
            wp.atomic_max(r_max, 0, r)

    @wp.kernel(enable_backward=False, module="unique")
    def find_couples(
        grid: wp.uint64,
        points: wp.array(dtype=V3),
        radius: wp.array(dtype=S),
        active: wp.array(dtype=wp.int32),
        r_max: wp.array(dtype=S),
        buffer: S,
        tri_group: wp.array(dtype=wp.int32),
        nbr_tri: wp.array(dtype=wp.vec3i),
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        capacity: int,
    ):
        """Couples (ti, tj), ti < tj triangle ids, meeting the criterion of the module docstring.

        count[0] must be zeroed before the launch. Every couple found increments it; only
        slots < capacity are written, so count[0] > capacity tells the host the size needed.
        """
        a = wp.tid()
        ti = active[a]
        p = points[a]
        ri = radius[a]
        gi = tri_group[ti]
        ni = nbr_tri[ti]
        q_radius = (S(2.0) * r_max[0] + buffer) * S(1.0 + QUERY_PAD)
        query = wp.hash_grid_query(grid, p, q_radius)
        b = int(0)
        while wp.hash_grid_query_next(query, b):
            tj = active[b]
            if tj <= ti:
                continue
            if gi >= 0 and tri_group[tj] == gi:
                continue
            d = points[b] - p
            reach = ri + radius[b] + buffer
            if d[0] * d[0] + d[1] * d[1] > reach * reach:
                continue
            # a pair sharing a joint is the joint's: cohesive while intact, then its faces'
            # contact is computed by the joint-contact kernel from the very step it breaks
            if ni[0] == tj or ni[1] == tj or ni[2] == tj:
                continue
            slot = wp.atomic_add(count, 0, 1)
            if slot < capacity:
                couples[slot] = wp.vec2i(ti, tj)

    @wp.func
    def travel_of_node(
        u: wp.array(dtype=V),
        u_ref: wp.array(dtype=V),
        v: wp.array(dtype=V),
        nodes: wp.array(dtype=wp.int32),
        i: int,
        buffer: S,
        max_travel: wp.array(dtype=S),
        max_speed: wp.array(dtype=S),
        redetect: wp.array(dtype=wp.int32),
    ):
        """node_travel's work for the listed node nodes[i] (also a thread range of contact_pass)."""
        n = nodes[i]
        d = wp.length(u[n] - u_ref[n])
        speed = wp.length(v[n])
        # read first: every thread max-ing into one address serialises (a CAS loop for
        # floats on CUDA); only the few nodes above the running maximum need the atomic
        if d > max_travel[0]:
            wp.atomic_max(max_travel, 0, d)
        if speed > max_speed[0]:
            wp.atomic_max(max_speed, 0, speed)
        if S(2.0) * d > buffer:
            redetect[0] = 1

    @wp.kernel(enable_backward=False, module="unique")
    def node_travel(
        u: wp.array(dtype=V),
        u_ref: wp.array(dtype=V),
        v: wp.array(dtype=V),
        nodes: wp.array(dtype=wp.int32),
        buffer: S,
        max_travel: wp.array(dtype=S),
        max_speed: wp.array(dtype=S),
        redetect: wp.array(dtype=wp.int32),
    ):
        """Travel |u - u_ref| of each listed node since the last detection, and its speed.

        max_travel[0] receives the largest (atomic_max, zeroed at detection); redetect[0]
        is set to 1 when 2 * travel > buffer (the Verlet buffer is used up); max_speed[0]
        the largest |v| (zeroed by the host when it plans the next chunk of steps).
        """
        travel_of_node(u, u_ref, v, nodes, wp.tid(), buffer, max_travel, max_speed, redetect)

    # --- the active set, on the device (BroadPhase.update_active: one small host read) --------
    @wp.kernel(enable_backward=False, module="unique")
    def mark_broken(
        joint_state: wp.array(dtype=wp.int32),
        joint_tris: wp.array(dtype=wp.vec2i),
        broken_prev: wp.array(dtype=wp.int32),
        tri_mask: wp.array(dtype=wp.int32),
        counts: wp.array(dtype=wp.int32),
    ):
        """Per joint j: once broken (joint_state != 0) both its triangles are active (tri_mask
        holds the free-edge mask on entry; concurrent writes store the same 1); counts[0] += 1
        for each joint whose broken flag differs from broken_prev, which is updated."""
        j = wp.tid()
        b = int(0)
        if joint_state[j] != 0:
            b = 1
            t = joint_tris[j]
            tri_mask[t[0]] = 1
            tri_mask[t[1]] = 1
        if b != broken_prev[j]:
            broken_prev[j] = b
            wp.atomic_add(counts, 0, 1)

    @wp.kernel(enable_backward=False, module="unique")
    def compact_mask(
        mask: wp.array(dtype=wp.int32),
        offsets: wp.array(dtype=wp.int32),
        mask_prev: wp.array(dtype=wp.int32),
        ids: wp.array(dtype=wp.int32),
        counts: wp.array(dtype=wp.int32),
        diff_slot: int,
        count_slot: int,
    ):
        """ids[offsets[i]] = i for every i with mask[i] (offsets: the exclusive scan of mask), so
        the ids come in ascending order, and counts[count_slot] = their number n. With n > 0,
        ids[n:] are zeroed (pad_ids may pad them otherwise); with n = 0 ids stay as they were.
        diff_slot >= 0: counts[diff_slot] += the entries of mask that differ from mask_prev,
        which is updated to mask."""
        i = wp.tid()
        last = mask.shape[0] - 1
        n = offsets[last] + mask[last]
        m = mask[i]
        if i == 0:
            counts[count_slot] = n
        if diff_slot >= 0 and m != mask_prev[i]:
            mask_prev[i] = m
            wp.atomic_add(counts, diff_slot, 1)
        if n > 0:
            if m != 0:
                ids[offsets[i]] = i
            if i >= n and i < ids.shape[0]:
                ids[i] = 0

    @wp.kernel(enable_backward=False, module="unique")
    def mark_nodes(
        tri_mask: wp.array(dtype=wp.int32),
        tri_nodes: wp.array(dtype=wp.vec3i),
        node_mask: wp.array(dtype=wp.int32),
    ):
        """node_mask[k] = 1 for the three nodes of every masked triangle (zeroed before)."""
        t = wp.tid()
        if tri_mask[t] != 0:
            nd = tri_nodes[t]
            node_mask[nd[0]] = 1
            node_mask[nd[1]] = 1
            node_mask[nd[2]] = 1

    @wp.kernel(enable_backward=False, module="unique")
    def pad_ids(ids: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), slot: int):
        """ids[counts[slot]:] = ids[0] (a launch over ids' length past the count repeats one entry,
        which changes no maximum); nothing when the count is 0."""
        i = wp.tid()
        n = counts[slot]
        if n > 0 and i >= n:
            ids[i] = ids[0]

    @wp.func
    def position64(X: wp.array(dtype=V), u: wp.array(dtype=V), n: int):
        """x = X + u of node n in float64, each term widened first (X as the model stores it: in float32
        models the host's float64 layout.X differs from it by its rounding)."""
        return wp.vec2d(wp.float64(X[n][0]) + wp.float64(u[n][0]), wp.float64(X[n][1]) + wp.float64(u[n][1]))

    @wp.kernel(enable_backward=False, module="unique")
    def active_radius(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_mask: wp.array(dtype=wp.int32),
        r_max: wp.array(dtype=wp.float64),
    ):
        """The largest bounding radius about the centroid of the masked triangles at x = X + u, in
        float64 whatever the model's type (it sizes the grid's cells), into r_max[0] (zeroed before)."""
        t = wp.tid()
        if tri_mask[t] == 0:
            return
        nd = tri_nodes[t]
        x0 = position64(X, u, nd[0])
        x1 = position64(X, u, nd[1])
        x2 = position64(X, u, nd[2])
        c = (x0 + x1 + x2) / wp.float64(3.0)
        r = wp.max(wp.max(wp.length(x0 - c), wp.length(x1 - c)), wp.length(x2 - c))
        wp.atomic_max(r_max, 0, r)

    @wp.kernel(enable_backward=False, module="unique")
    def pack_active(counts: wp.array(dtype=wp.int32), r_max: wp.array(dtype=wp.float64),
                    out: wp.array(dtype=wp.float64)):
        """The counts and the radius in one array, for one host read."""
        for k in range(4):
            out[k] = wp.float64(counts[k])
        out[4] = r_max[0]

    return types.SimpleNamespace(
        triangle_bounds=triangle_bounds, find_couples=find_couples, node_travel=node_travel,
        travel_of_node=travel_of_node, mark_broken=mark_broken, compact_mask=compact_mask, mark_nodes=mark_nodes,
        pad_ids=pad_ids, active_radius=active_radius, pack_active=pack_active,
        vec3=V3,
    )
