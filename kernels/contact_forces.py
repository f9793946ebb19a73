"""Contact forces per couple: distributed-potential normal force + Coulomb friction with slip history.

Spec section 5. For a couple (i, j) of triangles the normal nodal forces come from the
exact boundary integral (contact_geometry.pair_forces, both roles). Friction acts along
the tangent t of the couple's net normal force N (on i from j): an elastic tangential
spring of penalty p_t [Pa] on the accumulated tangential displacement delta [m] of i
relative to j (velocities weighted like the normal forces), capped by Coulomb,
|F_t| <= tan(phi_f) |N|, with an elastic-perfectly-plastic return (delta is reset to the
cap). delta is the per-couple slip history, carried across re-detections by key.
The friction force is spread over the nodes in proportion to their normal forces, so
it acts where the normal force acts (no spurious moment from the distribution).
"""
import types

import warp as wp

from .contact_broad import make_broad_phase
from .contact_geometry import make_contact_geometry

# Columns of the contact table (one row per material).
CT_NORMAL_PENALTY = 0  # p_n [Pa]
CT_TANGENTIAL_PENALTY = 1  # p_t [Pa]
CT_FRICTION = 2  # tan(phi_f) [-]
CT_COLUMNS = 3
# The contact table stays a 2-D array (unlike the material and joint rows, cst.material_row):
# with every argument 1-D, Warp's CPU backend compiles a kernel twice (constant-stride and
# generic), and contact_forces' couple function, called from both copies, was then no
# longer inlined, which made CPU contact slower.
# measured: studies/bench_core/README.md (contact table)

NO_KEY = 9223372036854775807  # int64 max: sorts after every real key
#: slip history of a couple of vertex-only neighbours not yet armed (see arm_state)
UNARMED = 1.0e30
UNARMED_TEST = 0.5e30  # slip above this: unarmed (a real slip is a few element sizes at most)
#: slots of the friction-work accumulator (its total is their sum): threads add into slot
#: tid % FRICTION_SLOTS, since float64 atomics on one address serialise (with every couple
#: slipping that alone was the fractured contact step)
#: measured: studies/bench_core/README.md (FRICTION_SLOTS)
FRICTION_SLOTS = 1024


def make_contact_forces(scalar, fast_math=False):
    """Contact-force kernels for one float type. fast_math: compile the fast mode's kernels
    (contact_forces, screen_couples, touching_couples, joint_contact) with approximate
    division and square root and denormals flushed (CUDA; float32 only is affected there).
    The deterministic mode's kernels never are."""
    S = scalar
    V = wp.types.vector(2, S)
    geo = make_contact_geometry(S)
    bp = make_broad_phase(S)  # its per-node travel check, for contact_pass
    fast = {"fast_math": bool(fast_math)}

    @wp.func
    def pair_constants(table: wp.array2d(dtype=S), mi: int, mj: int, rigid_i: int, rigid_j: int):
        """(p_n, p_t, mu) of a couple: a rigid side (platen) sets the friction, the deformable side the penalties."""
        pn = wp.max(table[mi, CT_NORMAL_PENALTY], table[mj, CT_NORMAL_PENALTY])
        pt = wp.max(table[mi, CT_TANGENTIAL_PENALTY], table[mj, CT_TANGENTIAL_PENALTY])
        mu = wp.min(table[mi, CT_FRICTION], table[mj, CT_FRICTION])
        if rigid_i != 0:
            pn = table[mj, CT_NORMAL_PENALTY]
            pt = table[mj, CT_TANGENTIAL_PENALTY]
            mu = table[mi, CT_FRICTION]
        elif rigid_j != 0:
            pn = table[mi, CT_NORMAL_PENALTY]
            pt = table[mi, CT_TANGENTIAL_PENALTY]
            mu = table[mj, CT_FRICTION]
        return pn, pt, mu

    @wp.func
    def relative_corners(X: wp.array(dtype=V), u: wp.array(dtype=V), a: wp.vec3i, b: wp.vec3i):
        """Corners of a and b relative to b's first node [m] (b0 is the origin), from X and u
        separately: float32 keeps small overlaps."""
        o = X[b[0]]
        ou = u[b[0]]
        return ((X[a[0]] - o) + (u[a[0]] - ou), (X[a[1]] - o) + (u[a[1]] - ou), (X[a[2]] - o) + (u[a[2]] - ou),
                (X[b[1]] - o) + (u[b[1]] - ou), (X[b[2]] - o) + (u[b[2]] - ou))

    @wp.func
    def boxes_apart(xa0: V, xa1: V, xa2: V, xb1: V, xb2: V):
        """True if the bounding boxes of a and b (b0 at the origin) do not overlap."""
        return (wp.min(wp.min(xa0[0], xa1[0]), xa2[0]) > wp.max(wp.max(S(0.0), xb1[0]), xb2[0])
                or wp.max(wp.max(xa0[0], xa1[0]), xa2[0]) < wp.min(wp.min(S(0.0), xb1[0]), xb2[0])
                or wp.min(wp.min(xa0[1], xa1[1]), xa2[1]) > wp.max(wp.max(S(0.0), xb1[1]), xb2[1])
                or wp.max(wp.max(xa0[1], xa1[1]), xa2[1]) < wp.min(wp.min(S(0.0), xb1[1]), xb2[1]))

    @wp.func
    def outside_edge(e0: V, e1: V, p0: V, p1: V, p2: V):
        """True if p0, p1, p2 all lie on or outside the edge e0 -> e1 of a CCW triangle."""
        d = e1 - e0
        return (geo.cross2(d, p0 - e0) <= S(0.0) and geo.cross2(d, p1 - e0) <= S(0.0)
                and geo.cross2(d, p2 - e0) <= S(0.0))

    @wp.func
    def triangles_overlap(xa0: V, xa1: V, xa2: V, xb1: V, xb2: V):
        """True if the CCW triangles a and b (b0 at the origin) overlap with positive area:
        no edge of either separates them (separating axes; touching counts as apart)."""
        xb0 = V(S(0.0), S(0.0))
        if (outside_edge(xa0, xa1, xb0, xb1, xb2) or outside_edge(xa1, xa2, xb0, xb1, xb2)
                or outside_edge(xa2, xa0, xb0, xb1, xb2)):
            return False
        if (outside_edge(xb0, xb1, xa0, xa1, xa2) or outside_edge(xb1, xb2, xa0, xa1, xa2)
                or outside_edge(xb2, xb0, xa0, xa1, xa2)):
            return False
        return True

    @wp.func
    def couple_parts(
        X: wp.array(dtype=V), u: wp.array(dtype=V), v: wp.array(dtype=V), a: wp.vec3i, b: wp.vec3i,
        pn: S, pt: S, mu: S, slip: S, dt: S,
    ):
        """Contact of triangles a and b: (touching, the 6 nodal forces [N/m] on a0 a1 a2 b0 b1 b2,
        the new slip [m], the friction work of this step [J/m])."""
        xa0, xa1, xa2, xb1, xb2 = relative_corners(X, u, a, b)
        zero = V(S(0.0), S(0.0))
        fa0, fa1, fa2, fb0, fb1, fb2 = geo.pair_forces(xa0, xa1, xa2, zero, xb1, xb2, pn)
        N = fa0 + fa1 + fa2
        nN = wp.length(N)
        if nN <= S(0.0):
            return int(0), zero, zero, zero, zero, zero, zero, S(0.0), wp.float64(0.0)
        n = N / nN
        t = V(-n[1], n[0])
        wa0 = wp.length(fa0)
        wa1 = wp.length(fa1)
        wa2 = wp.length(fa2)
        wb0 = wp.length(fb0)
        wb1 = wp.length(fb1)
        wb2 = wp.length(fb2)
        sa = wa0 + wa1 + wa2
        sb = wb0 + wb1 + wb2
        # friction only where both sides carry weight: in float32 one side's nodal forces can
        # underflow while the other's do not (a grazing touch), and the weights divide by sb
        Fa = V(S(0.0), S(0.0))
        Fb = V(S(0.0), S(0.0))
        trial = S(0.0)
        work = wp.float64(0.0)
        if sa > S(0.0) and sb > S(0.0):
            va = (v[a[0]] * wa0 + v[a[1]] * wa1 + v[a[2]] * wa2) / sa
            vb = (v[b[0]] * wb0 + v[b[1]] * wb1 + v[b[2]] * wb2) / sb
            trial = slip + wp.dot(va - vb, t) * dt
            cap = mu * nN
            ft = -pt * trial
            if wp.abs(ft) > cap:
                ft = -wp.sign(trial) * cap
                new = wp.sign(trial) * cap / pt
                work = wp.float64(cap) * wp.float64(wp.abs(trial - new))
                trial = new
            Fa = t * (ft / sa)
            Fb = t * (ft / sb)
        return (int(1), fa0 + Fa * wa0, fa1 + Fa * wa1, fa2 + Fa * wa2, fb0 - Fb * wb0, fb1 - Fb * wb1,
                fb2 - Fb * wb2, trial, work)

    @wp.func
    def add_work(friction_work: wp.array(dtype=wp.float64), lane: int, work: wp.float64):
        """Add friction work [J/m] into the lane's slot of the accumulator (atomics: the fast mode)."""
        if work > wp.float64(0.0):
            wp.atomic_add(friction_work, lane % friction_work.shape[0], work)

    @wp.func
    def add_forces(f_contact: wp.array(dtype=V), a: wp.vec3i, b: wp.vec3i, f0: V, f1: V, f2: V, f3: V, f4: V, f5: V):
        """Scatter a couple's 6 nodal forces [N/m] (atomics: the fast mode)."""
        wp.atomic_add(f_contact, a[0], f0)
        wp.atomic_add(f_contact, a[1], f1)
        wp.atomic_add(f_contact, a[2], f2)
        wp.atomic_add(f_contact, b[0], f3)
        wp.atomic_add(f_contact, b[1], f4)
        wp.atomic_add(f_contact, b[2], f5)

    @wp.func
    def corner_bonded(t: int, k: int, tri_edge_joint: wp.array(dtype=wp.int32), joint_state: wp.array(dtype=wp.int32)):
        """1 if neither joint on the two edges of split triangle t meeting at corner k has broken
        (a free edge has no joint and counts as bonded: it was free from the start)."""
        ca = tri_edge_joint[3 * t + k]  # edge k -> k+1; 2 j + side, or -1 (no joint)
        cb = tri_edge_joint[3 * t + (k + 2) % 3]  # edge k-1 -> k
        ok = int(1)
        if ca >= 0:
            if joint_state[ca // 2] != 0:
                ok = 0
        if cb >= 0:
            if joint_state[cb // 2] != 0:
                ok = 0
        return ok

    @wp.func
    def shares_vertex(ti: int, tj: int, corner_vertex: wp.array(dtype=wp.vec3i)):
        """1 if split triangles ti, tj have a mesh vertex in common (vertex-only neighbours)."""
        vi = corner_vertex[ti]
        vj = corner_vertex[tj]
        for a in range(3):
            if vi[a] >= 0:
                if vi[a] == vj[0] or vi[a] == vj[1] or vi[a] == vj[2]:
                    return 1
        return 0

    @wp.func
    def bonded(ti: int, tj: int, corner_vertex: wp.array(dtype=wp.vec3i),
               tri_edge_joint: wp.array(dtype=wp.int32), joint_state: wp.array(dtype=wp.int32)):
        """1 if split triangles ti, tj share a mesh vertex where either keeps all its joints intact.

        Such a corner is still held by the material around it (its edge neighbours' joints, or
        their contact once broken), so contact between vertex-only neighbours there would act on
        overlaps the joints' own deformation makes, and the distributed-potential force on the
        wedge-shaped overlaps of two corners hinged at one vertex is not conservative (it
        created energy: tests/test_contact_dynamics.py, studies/stability). Their contact starts
        on the step the last joint at either corner breaks (both corners free).
        """
        vi = corner_vertex[ti]
        vj = corner_vertex[tj]
        for a in range(3):
            if vi[a] >= 0:
                for b in range(3):
                    if vi[a] == vj[b]:
                        if corner_bonded(ti, a, tri_edge_joint, joint_state) != 0:
                            return 1
                        if corner_bonded(tj, b, tri_edge_joint, joint_state) != 0:
                            return 1
        return 0

    @wp.func
    def arm_state(ti: int, tj: int, slip: S, corner_vertex: wp.array(dtype=wp.vec3i),
                  tri_edge_joint: wp.array(dtype=wp.int32), joint_state: wp.array(dtype=wp.int32)):
        """(active, slip) of a couple before its forces: vertex-only neighbours are armed only
        once their corners are free (not bonded) and apart.

        Two corners hinged at one vertex usually overlap already when the last joint there
        breaks; pushing that overlap apart gave back energy the couple never stored (bug B,
        tests/test_contact_dynamics.py). Like an initially overlapping pair in DEM, such a
        couple waits (slip = UNARMED) until it first stops touching, then acts as any other.
        Returns active = 2 for "unarmed: compute the overlap, apply nothing unless apart".
        """
        if shares_vertex(ti, tj, corner_vertex) == 0:
            return int(1), slip
        if bonded(ti, tj, corner_vertex, tri_edge_joint, joint_state) != 0:
            return int(0), S(UNARMED)
        if slip >= S(UNARMED_TEST):
            return int(2), S(0.0)
        return int(1), slip

    @wp.func
    def unarmed_slip(X: wp.array(dtype=V), u: wp.array(dtype=V), tri_nodes: wp.array(dtype=wp.vec3i), ij: wp.vec2i,
                     slip: S):
        """An unarmed couple's new slip: still UNARMED while the corners overlap, 0 (armed) once apart.
        Only whether they overlap matters (no forces either way), which the separating-axis
        test answers without the force integrals."""
        xa0, xa1, xa2, xb1, xb2 = relative_corners(X, u, tri_nodes[ij[0]], tri_nodes[ij[1]])
        if triangles_overlap(xa0, xa1, xa2, xb1, xb2):
            return slip
        return S(0.0)

    @wp.func
    def screen_couple(
        X: wp.array(dtype=V), u: wp.array(dtype=V), tri_nodes: wp.array(dtype=wp.vec3i), ij: wp.vec2i, slip: S,
        corner_vertex: wp.array(dtype=wp.vec3i), tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32),
    ):
        """(1, slip [m]) if a couple of the broad phase's list needs its force integrals, else
        (0, its new slip): bonded, still unarmed, or bounding boxes apart."""
        active, s = arm_state(ij[0], ij[1], slip, corner_vertex, tri_edge_joint, joint_state)
        if active == 0:
            return int(0), s
        if active == 2:
            return int(0), unarmed_slip(X, u, tri_nodes, ij, slip)
        # bounding boxes apart: no overlap, no force (most listed couples, since the Verlet list
        # holds every pair within the buffer): skip the clipping. Not for a broken joint's faces
        # (couple_parts), whose boxes always overlap: there the test only cost time.
        xa0, xa1, xa2, xb1, xb2 = relative_corners(X, u, tri_nodes[ij[0]], tri_nodes[ij[1]])
        if boxes_apart(xa0, xa1, xa2, xb1, xb2):
            return int(0), S(0.0)
        return int(1), s

    @wp.func
    def touching_couple(
        X: wp.array(dtype=V), u: wp.array(dtype=V), v: wp.array(dtype=V), tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32), tri_rigid: wp.array(dtype=wp.int32), table: wp.array2d(dtype=S),
        ij: wp.vec2i, slip: S, dt: S,
    ):
        """couple_parts of a listed couple that passed screen_couple, with its material constants."""
        pn, pt, mu = pair_constants(table, tri_material[ij[0]], tri_material[ij[1]], tri_rigid[ij[0]], tri_rigid[ij[1]])
        return couple_parts(X, u, v, tri_nodes[ij[0]], tri_nodes[ij[1]], pn, pt, mu, slip, dt)

    @wp.func
    def listed_couple(
        X: wp.array(dtype=V), u: wp.array(dtype=V), v: wp.array(dtype=V), tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32), tri_rigid: wp.array(dtype=wp.int32), table: wp.array2d(dtype=S),
        ij: wp.vec2i, slip: S, corner_vertex: wp.array(dtype=wp.vec3i), tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32), dt: S,
    ):
        """A couple of the broad phase's list: (apply, its 6 nodal forces [N/m], new slip [m],
        friction work [J/m]); apply = 0 (forces zero) when apart, bonded or still unarmed."""
        zero = V(S(0.0), S(0.0))
        touch, s = screen_couple(X, u, tri_nodes, ij, slip, corner_vertex, tri_edge_joint, joint_state)
        if touch == 0:
            return int(0), zero, zero, zero, zero, zero, zero, s, wp.float64(0.0)
        return touching_couple(X, u, v, tri_nodes, tri_material, tri_rigid, table, ij, s, dt)

    @wp.func
    def apply_couple(f_contact: wp.array(dtype=V), slip: wp.array(dtype=S), c: int, a: wp.vec3i, b: wp.vec3i,
                     apply: int, f0: V, f1: V, f2: V, f3: V, f4: V, f5: V, s: S, work: wp.float64):
        """Store couple c's new slip [m] (a listed couple, or a broken joint's faces) and, where it
        applies, scatter its nodal forces [N/m] (atomics); returns its friction work [J/m] (0
        where it does not apply)."""
        slip[c] = s
        if apply != 0:
            add_forces(f_contact, a, b, f0, f1, f2, f3, f4, f5)
            return work
        return wp.float64(0.0)

    @wp.func
    def store_parts(
        parts: wp.array(dtype=V), first: int, f0: V, f1: V, f2: V, f3: V, f4: V, f5: V,
    ):
        parts[first] = f0
        parts[first + 1] = f1
        parts[first + 2] = f2
        parts[first + 3] = f3
        parts[first + 4] = f4
        parts[first + 5] = f5

    @wp.func
    def lane_couples(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        tri_rigid: wp.array(dtype=wp.int32),
        table: wp.array2d(dtype=S),
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        slip: wp.array(dtype=S),
        corner_vertex: wp.array(dtype=wp.vec3i),
        tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32),
        dt: S,
        f_contact: wp.array(dtype=V),
        friction_work: wp.array(dtype=wp.float64),
        lane: int,
        lanes: int,
    ):
        """contact_forces' work for one lane: the listed couples lane, lane + lanes, ..."""
        work_sum = wp.float64(0.0)
        for c in range(lane, wp.min(count[0], couples.shape[0]), lanes):
            ij = couples[c]
            apply, f0, f1, f2, f3, f4, f5, s, work = listed_couple(
                X, u, v, tri_nodes, tri_material, tri_rigid, table, ij, slip[c], corner_vertex, tri_edge_joint,
                joint_state, dt)
            work_sum += apply_couple(f_contact, slip, c, tri_nodes[ij[0]], tri_nodes[ij[1]], apply, f0, f1, f2, f3,
                                     f4, f5, s, work)
        add_work(friction_work, lane, work_sum)

    @wp.kernel(enable_backward=False, module="unique", module_options=fast)
    def contact_forces(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        tri_rigid: wp.array(dtype=wp.int32),
        table: wp.array2d(dtype=S),
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        slip: wp.array(dtype=S),
        corner_vertex: wp.array(dtype=wp.vec3i),
        tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32),
        dt: S,
        f_contact: wp.array(dtype=V),
        friction_work: wp.array(dtype=wp.float64),
        lanes: int,
    ):
        """Normal and friction forces of every couple of the broad phase, added into f_contact,
        in one pass (screen_couples + touching_couples fused: fewer steps in each lane's chain of
        dependent loads, so the better choice for short lists and on the CPU).

        Launched over `lanes` threads (Contact._size_launch) that stride through the listed
        couples; each lane adds its couples' friction work [J/m] into its slot of
        friction_work once, at the end.
        """
        lane_couples(X, u, v, tri_nodes, tri_material, tri_rigid, table, couples, count, slip, corner_vertex,
                     tri_edge_joint, joint_state, dt, f_contact, friction_work, wp.tid(), lanes)

    @wp.kernel(enable_backward=False, module="unique", module_options=fast)
    def screen_couples(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        slip: wp.array(dtype=S),
        corner_vertex: wp.array(dtype=wp.vec3i),
        tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32),
        touching: wp.array(dtype=wp.int32),
        touch_count: wp.array(dtype=wp.int32),
        lanes: int,
    ):
        """First half of the fast mode's couple forces: the listed couples that need their force
        integrals go to touching[0 .. touch_count) (touch_count zeroed before); the others get
        their new slip here.

        Split from touching_couples so a warp of the integrals has every lane busy: in a
        compressed fragment pile about 4 in 10 listed couples overlap, mixed through the
        list (Contact uses the split for long lists on CUDA, contact_forces otherwise).
        Launched over `lanes` threads (Contact._size_launch) that stride through the list;
        one lane keeps the list's order.
        """
        for c in range(wp.tid(), wp.min(count[0], couples.shape[0]), lanes):
            touch, s = screen_couple(X, u, tri_nodes, couples[c], slip[c], corner_vertex, tri_edge_joint,
                                     joint_state)
            if touch != 0:
                slot = wp.atomic_add(touch_count, 0, 1)
                if slot < touching.shape[0]:  # always, unless replayed without the counter's reset
                    touching[slot] = c
            else:
                slip[c] = s

    @wp.kernel(enable_backward=False, module="unique", module_options=fast)
    def touching_couples(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        tri_rigid: wp.array(dtype=wp.int32),
        table: wp.array2d(dtype=S),
        couples: wp.array(dtype=wp.vec2i),
        touching: wp.array(dtype=wp.int32),
        touch_count: wp.array(dtype=wp.int32),
        slip: wp.array(dtype=S),
        dt: S,
        f_contact: wp.array(dtype=V),
        friction_work: wp.array(dtype=wp.float64),
        lanes: int,
    ):
        """Second half: normal and friction forces of the couples screen_couples listed, added
        into f_contact; each lane adds its couples' friction work [J/m] into its slot of
        friction_work once, at the end."""
        lane = wp.tid()
        work_sum = wp.float64(0.0)
        for i in range(lane, wp.min(touch_count[0], touching.shape[0]), lanes):
            c = touching[i]
            ij = couples[c]
            apply, f0, f1, f2, f3, f4, f5, s, work = touching_couple(
                X, u, v, tri_nodes, tri_material, tri_rigid, table, ij, slip[c], dt)
            work_sum += apply_couple(f_contact, slip, c, tri_nodes[ij[0]], tri_nodes[ij[1]], apply, f0, f1, f2, f3,
                                     f4, f5, s, work)
        add_work(friction_work, lane, work_sum)

    @wp.func
    def joint_faces(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        joint_edges: wp.array(dtype=wp.vec4i),
        joint_constants: wp.array(dtype=wp.types.vector(3, S)),
        slip: wp.array(dtype=S),
        dt: S,
        f_contact: wp.array(dtype=V),
        friction_work: wp.array(dtype=wp.float64),
        j: int,
    ):
        """joint_contact's work for the broken joint j. The callers test joint_state first: on the CPU
        a call that is not inlined costs the argument copies even for the intact joints it skips."""
        e = joint_edges[j]
        c = joint_constants[j]
        a = tri_nodes[e[0]]
        b = tri_nodes[e[2]]
        touching, f0, f1, f2, f3, f4, f5, trial, work = couple_parts(X, u, v, a, b, c[0], c[1], c[2], slip[j], dt)
        add_work(friction_work, j, apply_couple(f_contact, slip, j, a, b, touching, f0, f1, f2, f3, f4, f5,
                                                trial, work))

    @wp.kernel(enable_backward=False, module="unique", module_options=fast)
    def joint_contact(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        joint_edges: wp.array(dtype=wp.vec4i),
        joint_state: wp.array(dtype=wp.int32),
        joint_constants: wp.array(dtype=wp.types.vector(3, S)),
        slip: wp.array(dtype=S),
        dt: S,
        f_contact: wp.array(dtype=V),
        friction_work: wp.array(dtype=wp.float64),
    ):
        """Contact of the two faces of every broken joint (the broad phase leaves joint pairs out).

        Starts on the step the joint breaks, so compressed faces never pass through each
        other while waiting for a re-detection. joint_constants: (p_n, p_t, mu) per joint,
        p_n scaled so the faces' normal stiffness equals the joint's compressive penalty
        (no jump in force, so no energy is created, when a compressed joint breaks).
        """
        j = wp.tid()
        if joint_state[j] != 0:
            joint_faces(X, u, v, tri_nodes, joint_edges, joint_constants, slip, dt, f_contact, friction_work, j)

    @wp.kernel(enable_backward=False, module="unique", module_options=fast)
    def contact_pass(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        tri_rigid: wp.array(dtype=wp.int32),
        table: wp.array2d(dtype=S),
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        slip: wp.array(dtype=S),
        corner_vertex: wp.array(dtype=wp.vec3i),
        tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32),
        dt: S,
        f_contact: wp.array(dtype=V),
        friction_work: wp.array(dtype=wp.float64),
        lanes: int,
        joint_edges: wp.array(dtype=wp.vec4i),
        joint_constants: wp.array(dtype=wp.types.vector(3, S)),
        joint_slip: wp.array(dtype=S),
        u_ref: wp.array(dtype=V),
        active_nodes: wp.array(dtype=wp.int32),
        buffer: S,
        max_travel: wp.array(dtype=S),
        max_speed: wp.array(dtype=S),
        redetect: wp.array(dtype=wp.int32),
        travel_lanes: int,
    ):
        """A step's contact work in one launch (the fast mode's fused pass): threads
        [0, travel_lanes) the Verlet travel check (node_travel), the next `lanes` the listed
        couples (contact_forces), the rest one joint each (joint_contact). The three read u and
        v and write disjoint outputs but f_contact and friction_work, which take atomics, so this
        is the three launches' work with two fewer nodes in the step's dependent chain; on the
        CPU, whose threads run in order, their very sums."""
        t = wp.tid()
        if t < travel_lanes:
            bp.travel_of_node(u, u_ref, v, active_nodes, t, buffer, max_travel, max_speed, redetect)
        elif t < travel_lanes + lanes:
            lane_couples(X, u, v, tri_nodes, tri_material, tri_rigid, table, couples, count, slip, corner_vertex,
                         tri_edge_joint, joint_state, dt, f_contact, friction_work, t - travel_lanes, lanes)
        elif joint_state[t - travel_lanes - lanes] != 0:
            joint_faces(X, u, v, tri_nodes, joint_edges, joint_constants, joint_slip, dt, f_contact, friction_work,
                        t - travel_lanes - lanes)

    # --- deterministic mode: every contribution to its own slot, then fixed-order sums ----------
    # A couple c writes its 6 nodal forces to parts[6c .. 6c+5] and its friction work to
    # friction_parts[c]; broken joint j to parts[6(first + j) ..] and friction_parts[first + j]
    # (first = the couple capacity). Each node then sums its entries in ascending slot order
    # (gather_contact over the lists of contact_entries), and the friction work is summed in
    # a fixed order (friction_partials + friction_total). On the CPU, with one lane, these are
    # the very sums the atomics form (threads run in order there), so results are identical.

    @wp.kernel(enable_backward=False, module="unique")
    def contact_parts(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        tri_rigid: wp.array(dtype=wp.int32),
        table: wp.array2d(dtype=S),
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        slip: wp.array(dtype=S),
        corner_vertex: wp.array(dtype=wp.vec3i),
        tri_edge_joint: wp.array(dtype=wp.int32),
        joint_state: wp.array(dtype=wp.int32),
        dt: S,
        parts: wp.array(dtype=V),
        friction_parts: wp.array(dtype=wp.float64),
    ):
        """contact_forces with each couple's nodal forces [N/m] and friction work [J/m] in its own slots."""
        c = wp.tid()
        if c >= count[0]:
            friction_parts[c] = wp.float64(0.0)
            return
        apply, f0, f1, f2, f3, f4, f5, s, work = listed_couple(
            X, u, v, tri_nodes, tri_material, tri_rigid, table, couples[c], slip[c], corner_vertex, tri_edge_joint,
            joint_state, dt)
        slip[c] = s
        store_parts(parts, 6 * c, f0, f1, f2, f3, f4, f5)
        friction_parts[c] = work

    @wp.kernel(enable_backward=False, module="unique")
    def joint_parts(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        joint_edges: wp.array(dtype=wp.vec4i),
        joint_state: wp.array(dtype=wp.int32),
        joint_constants: wp.array(dtype=wp.types.vector(3, S)),
        slip: wp.array(dtype=S),
        dt: S,
        first: int,
        parts: wp.array(dtype=V),
        friction_parts: wp.array(dtype=wp.float64),
    ):
        """joint_contact into slots first + j; an intact joint leaves its slots at zero (joints never heal)."""
        j = wp.tid()
        if joint_state[j] == 0:
            return
        e = joint_edges[j]
        c = joint_constants[j]
        touching, f0, f1, f2, f3, f4, f5, trial, work = couple_parts(
            X, u, v, tri_nodes[e[0]], tri_nodes[e[2]], c[0], c[1], c[2], slip[j], dt)
        slip[j] = trial
        store_parts(parts, 6 * (first + j), f0, f1, f2, f3, f4, f5)
        friction_parts[first + j] = work

    @wp.kernel(enable_backward=False, module="unique")
    def contact_entries(
        couples: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
        tri_nodes: wp.array(dtype=wp.vec3i),
        joint_edges: wp.array(dtype=wp.vec4i),
        first: int,
        n_nodes: int,
        node_key: wp.array(dtype=wp.int32),
        slot: wp.array(dtype=wp.int32),
    ):
        """Entry e = 6 p + k (p: couple or first + joint, k: node a0 a1 a2 b0 b1 b2): its node (n_nodes if unused)."""
        e = wp.tid()
        p = e // 6
        k = e - 6 * p
        tri = int(-1)
        if p < first:
            if p < wp.min(count[0], first):
                ij = couples[p]
                tri = ij[0]
                if k >= 3:
                    tri = ij[1]
        else:
            je = joint_edges[p - first]
            tri = je[0]
            if k >= 3:
                tri = je[2]
        node = n_nodes
        if tri >= 0:
            node = tri_nodes[tri][k % 3]
        node_key[e] = node
        slot[e] = e

    @wp.kernel(enable_backward=False, module="unique")
    def contact_segments(node_key: wp.array(dtype=wp.int32), n_entries: int, n_nodes: int,
                         seg_start: wp.array(dtype=wp.int32), seg_end: wp.array(dtype=wp.int32)):
        """Range [seg_start[n], seg_end[n]) of node n in the entries sorted by node (both zeroed first)."""
        e = wp.tid()
        n = node_key[e]
        if n >= n_nodes:
            return
        if e == 0 or node_key[e - 1] != n:
            seg_start[n] = e
        if e == n_entries - 1 or node_key[e + 1] != n:
            seg_end[n] = e + 1

    @wp.kernel(enable_backward=False, module="unique")
    def gather_contact(seg_start: wp.array(dtype=wp.int32), seg_end: wp.array(dtype=wp.int32),
                       slot: wp.array(dtype=wp.int32), parts: wp.array(dtype=V), f_contact: wp.array(dtype=V)):
        """f_contact[n] += the node's entries [N/m], in ascending slot order."""
        n = wp.tid()
        f = V(S(0.0), S(0.0))
        for e in range(seg_start[n], seg_end[n]):
            f += parts[slot[e]]
        f_contact[n] = f_contact[n] + f

    @wp.kernel(enable_backward=False, module="unique")
    def friction_partials(friction_parts: wp.array(dtype=wp.float64), n: int, lanes: int,
                          friction_work: wp.array(dtype=wp.float64), partial: wp.array(dtype=wp.float64)):
        """Lane l sums entries l, l + lanes, ... in order (lane 0 from the running total) [J/m]."""
        lane = wp.tid()
        s = wp.float64(0.0)
        if lane == 0:
            s = friction_work[0]
        for i in range(lane, n, lanes):
            s += friction_parts[i]
        partial[lane] = s

    @wp.kernel(enable_backward=False, module="unique")
    def friction_total(partial: wp.array(dtype=wp.float64), lanes: int, friction_work: wp.array(dtype=wp.float64)):
        s = partial[0]
        for lane in range(1, lanes):
            s += partial[lane]
        friction_work[0] = s

    @wp.kernel(enable_backward=False, module="unique")
    def chunk_flags(joint_broke: wp.array(dtype=wp.int32), redetect: wp.array(dtype=wp.int32),
                    max_travel: wp.array(dtype=S), max_speed: wp.array(dtype=S), flags: wp.array(dtype=wp.vec4d)):
        """(a joint broke, re-detection due, largest travel [m], largest speed [m/s]) in one array."""
        flags[0] = wp.vec4d(wp.float64(joint_broke[0]), wp.float64(redetect[0]), wp.float64(max_travel[0]),
                            wp.float64(max_speed[0]))

    @wp.kernel(enable_backward=False, module="unique")
    def permute_couples(order: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                        couples: wp.array(dtype=wp.vec2i), out: wp.array(dtype=wp.vec2i)):
        """out[c] = couples[order[c]] for the listed couples (order from the key sort)."""
        c = wp.tid()
        if c < wp.min(count[0], couples.shape[0]):
            out[c] = couples[order[c]]

    @wp.kernel(enable_backward=False, module="unique")
    def couple_keys(couples: wp.array(dtype=wp.vec2i), count: wp.array(dtype=wp.int32), n_tri: wp.int64,
                    keys: wp.array(dtype=wp.int64), order: wp.array(dtype=wp.int32)):
        """Sort keys i * n_tri + j of the listed couples (NO_KEY past the count)."""
        c = wp.tid()
        order[c] = c
        if c < wp.min(count[0], couples.shape[0]):
            ij = couples[c]
            keys[c] = wp.int64(ij[0]) * n_tri + wp.int64(ij[1])
        else:
            keys[c] = wp.int64(NO_KEY)

    @wp.kernel(enable_backward=False, module="unique")
    def gather_history(order: wp.array(dtype=wp.int32), slip: wp.array(dtype=S), sorted_slip: wp.array(dtype=S)):
        c = wp.tid()
        sorted_slip[c] = slip[order[c]]

    @wp.kernel(enable_backward=False, module="unique")
    def restore_history(
        couples: wp.array(dtype=wp.vec2i), count: wp.array(dtype=wp.int32), n_tri: wp.int64,
        old_keys: wp.array(dtype=wp.int64), n_old: int, old_slip: wp.array(dtype=S), slip: wp.array(dtype=S),
        corner_vertex: wp.array(dtype=wp.vec3i),
    ):
        """Give each couple the slip history it had under the previous detection (binary search by
        key); a couple seen for the first time starts at 0, or UNARMED for vertex-only neighbours."""
        c = wp.tid()
        if c >= wp.min(count[0], couples.shape[0]):
            return
        ij = couples[c]
        key = wp.int64(ij[0]) * n_tri + wp.int64(ij[1])
        lo = int(0)
        hi = n_old
        while lo < hi:
            mid = (lo + hi) // 2
            if old_keys[mid] < key:
                lo = mid + 1
            else:
                hi = mid
        s = S(0.0)
        if shares_vertex(ij[0], ij[1], corner_vertex) != 0:
            s = S(UNARMED)
        if lo < n_old:
            if old_keys[lo] == key:
                s = old_slip[lo]
        slip[c] = s

    # --- launch wrappers (Contact's per-step launches) --------------------------------------
    # Positional arrays, not @wp.struct groups: with the couple arrays in a struct the CPU's
    # contact_forces ran 1.16-1.4x as long (2e4 fractured bench scene, 2-core Xeon; see
    # studies/bench_core/README.md (launch wrappers)), so the groups stay in the step kernels.
    def launch_couple_forces(model, state, c, lanes: int, dt, split: bool):
        """The listed couples' forces into state.f_contact over `lanes` threads: contact_forces
        (one fused pass), or if split, screen_couples then touching_couples. c: the Contact
        (its table, couple list, slip history, corner vertices, touching list, friction work)."""
        bp = c.bp
        if not split:
            wp.launch(contact_forces, lanes, device=model.device, inputs=[
                model.X, state.u, state.v, model.tri_nodes, model.tri_material, model.tri_rigid, c.table,
                bp.couple_list, bp.count, c.slip, c.corner_vertex, model.tri_edge_joint, state.joint_state, dt,
                state.f_contact, c.friction_work, lanes])
            return
        c.touch_count.zero_()
        wp.launch(screen_couples, lanes, device=model.device, inputs=[
            model.X, state.u, model.tri_nodes, bp.couple_list, bp.count, c.slip, c.corner_vertex,
            model.tri_edge_joint, state.joint_state, c.touching, c.touch_count, lanes])
        wp.launch(touching_couples, lanes, device=model.device, inputs=[
            model.X, state.u, state.v, model.tri_nodes, model.tri_material, model.tri_rigid, c.table, bp.couple_list,
            c.touching, c.touch_count, c.slip, dt, state.f_contact, c.friction_work, lanes])

    def launch_contact_pass(model, state, c, lanes: int, dt):
        """contact_pass: the travel check of the broad phase's active nodes, the listed couples'
        forces over `lanes` threads and the broken joints' faces, in one launch."""
        b = c.bp
        wp.launch(contact_pass, b.travel_lanes + lanes + model.n_joints, device=model.device, inputs=[
            model.X, state.u, state.v, model.tri_nodes, model.tri_material, model.tri_rigid, c.table,
            b.couple_list, b.count, c.slip, c.corner_vertex, model.tri_edge_joint, state.joint_state, dt,
            state.f_contact, c.friction_work, lanes, c.joint_edges, c.joint_constants, c.joint_slip,
            b.u_ref, b.active_nodes, S(b.buffer), b.max_travel, b.max_speed, b.redetect, b.travel_lanes])

    def launch_joint_contact(model, state, c, dt):
        """joint_contact over the model's joints (the broken ones' faces) into state.f_contact."""
        wp.launch(joint_contact, model.n_joints, device=model.device, inputs=[
            model.X, state.u, state.v, model.tri_nodes, c.joint_edges, state.joint_state, c.joint_constants,
            c.joint_slip, dt, state.f_contact, c.friction_work])

    def launch_parts(model, state, c, dt):
        """The deterministic mode's contributions: contact_parts over the list's capacity, then
        joint_parts (slots from the capacity on) over the model's joints."""
        cap = c.bp.capacity
        wp.launch(contact_parts, cap, device=model.device, inputs=[
            model.X, state.u, state.v, model.tri_nodes, model.tri_material, model.tri_rigid, c.table,
            c.bp.couple_list, c.bp.count, c.slip, c.corner_vertex, model.tri_edge_joint, state.joint_state, dt,
            c.parts, c.friction_parts])
        if model.n_joints:
            wp.launch(joint_parts, model.n_joints, device=model.device, inputs=[
                model.X, state.u, state.v, model.tri_nodes, c.joint_edges, state.joint_state, c.joint_constants,
                c.joint_slip, dt, cap, c.parts, c.friction_parts])

    return types.SimpleNamespace(launch_couple_forces=launch_couple_forces, launch_joint_contact=launch_joint_contact,
                                 launch_contact_pass=launch_contact_pass, contact_pass=contact_pass,
                                 launch_parts=launch_parts,
                                 contact_forces=contact_forces, screen_couples=screen_couples,
                                 touching_couples=touching_couples,
                                 joint_contact=joint_contact, couple_keys=couple_keys,
                                 gather_history=gather_history, restore_history=restore_history,
                                 contact_parts=contact_parts, joint_parts=joint_parts, contact_entries=contact_entries,
                                 contact_segments=contact_segments, gather_contact=gather_contact,
                                 friction_partials=friction_partials, friction_total=friction_total,
                                 permute_couples=permute_couples, chunk_flags=chunk_flags)
