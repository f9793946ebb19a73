"""The explicit step: loads, element forces, nodal integration, clock.

Central difference, velocity first (spec section 2): v += dt f/m, then u += dt v.

Split (breakable) triangles own their three nodes, so one thread per triangle computes
the CST forces, gathers the forces of the joints on its edges, and integrates its own
nodes: no atomics, no force array round trip. Nodes shared by several triangles
(unbreakable and rigid bodies) take the two-pass route: element forces into a corner
buffer, then a gather per node (deterministic, no atomics).

Work accounting uses the trapezoidal rule consistent with central difference:
dW = f^n . (v^{n-1/2} + v^{n+1/2})/2 dt, accumulated in float64 per slot. split_step has
one slot per SPLIT_BLOCK triangles. On CUDA it sums its triangles' increments (in the
scalar type) over each thread block (a tile reduction) and one lane adds the sum to the
block's slot: 64 B per block and step instead of per triangle. On the CPU a block is one
lane and the lanes run one after another, so each adds its own increment to the slot of
its SPLIT_BLOCK (one layout for both devices, and 32 B per 256 triangles of memory
instead of per triangle).
"""

import types

import numpy as np
import warp as wp

from .cst import MAT_COLUMNS, MAT_DENSITY, MAT_LAMBDA, MAT_MU, MAT_VISCOSITY, make_cst, material_row
from .structs import fill

# Bits of node_bc: which velocity components are prescribed.
BC_X = 1
BC_Y = 2
# Bits of tri_flags.
TRI_HAS_BC = 1  # a node of the triangle has a prescribed velocity component (the Control's tri_info: Control.fix adds it)
TRI_HAS_LOAD = 2  # a node of the triangle receives external loads (f_ext)
# split_step reads a triangle's material and flags as one int32 (tri_info):
# flags | material << TRI_MATERIAL_SHIFT.
TRI_MATERIAL_SHIFT = 2
TRI_FLAGS = (1 << TRI_MATERIAL_SHIFT) - 1  # the flag bits of tri_info

# Load kinds.
LOAD_NODAL = 0  # force [N/m] on node a
LOAD_TRACTION = 1  # fixed traction [Pa] on edge (a, b), per reference length
LOAD_PRESSURE = 2  # follower pressure [Pa] on edge (a, b): normal to the current edge

# status[0]: what went wrong, status[1]: first step it did, status[2]: triangle or node.
STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_RUNAWAY = 2
STATUS_NO_STEP = 2147483647

# Work slots (vec4d): external work, work absorbed by joints, damping dissipation, contact work.
W_EXT = 0
W_JOINT = 1
W_DAMP = 2
W_CONTACT = 3

#: threads per block of split_step on CUDA (its launch is rounded up to whole blocks)
SPLIT_BLOCK = 256
#: triangles per thread of split_step_chunked (the CPU form)
SPLIT_CHUNK = 64


def split_work_slots(n_split: int) -> int:
    """Work slots of the split triangles: one per SPLIT_BLOCK of them (beside SPLIT_BLOCK, so
    that the Model's layout and the memory estimate read it from where the kernels define it)."""
    return -(-n_split // SPLIT_BLOCK)


def make_step(scalar):
    """Step kernels for one float type."""
    S = scalar
    V = wp.types.vector(2, S)
    V4 = wp.types.vector(4, S)
    MR = material_row(S)
    cst = make_cst(S)
    largest = float(np.finfo(np.float32 if S == wp.float32 else np.float64).max)
    # split_step's launch bounds: at most 128 registers in float32, so two 256-thread blocks fit on an SM
    SPLIT_BOUNDS = (SPLIT_BLOCK, 2) if S == wp.float32 else None
    ChunkS = wp.types.vector(SPLIT_CHUNK, S)  # per-triangle values of one chunk, in local memory
    ChunkI = wp.types.vector(SPLIT_CHUNK, wp.int32)

    # The argument sets the step kernels share (built by the launch wrappers at the end of
    # make_step). A captured launch keeps the arrays a struct held at capture: make them once
    # per model / state and do not reassign their members (the Solver re-captures when the
    # contact's generation moves; these never change).
    @wp.struct
    class NodeBC:
        """Prescribed nodal velocities: the components (BC_X | BC_Y bits per node; the Control's
        node_bc), the velocity [m/s] (the Control's node_bc_vel), scaled by the amplitude of
        programme prog[n] of the table programs (start, ramp [s])."""
        kind: wp.array(dtype=wp.int32)
        vel: wp.array(dtype=V)
        prog: wp.array(dtype=wp.int32)
        programs: wp.array(dtype=wp.vec2d)

    @wp.struct
    class Clock:
        """The State's clock: time t_n [s] and step n (one element each; advance_clock moves them)."""
        time: wp.array(dtype=wp.float64)
        step: wp.array(dtype=wp.int32)

    @wp.struct
    class StepParams:
        """The step's uniform values: dt [s], gravity [m/s^2], nodal damping alpha [1/s],
        whether to accumulate work and whether contact forces (f_contact) are read."""
        dt: S
        gravity: V
        alpha: S
        track_work: int
        has_contact: int

    @wp.struct
    class StepState:
        """The State's arrays a step reads, advances and clears."""
        u: wp.array(dtype=V)
        v: wp.array(dtype=V)
        f_ext: wp.array(dtype=V)
        f_contact: wp.array(dtype=V)
        joint_force: wp.array(dtype=V)
        work: wp.array(dtype=wp.vec4d)
        reaction: wp.array(dtype=V)
        status: wp.array(dtype=wp.int32)

    @wp.struct
    class SplitMesh:
        """The Model's split triangles: reference coordinates [m] of their own nodes (3t..3t+2),
        the joint slot of each edge (tri_edge_joint), material and flags (tri_info: the Control's,
        whose TRI_HAS_BC bits Control.fix may add during a run), the material table, and their count."""
        X: wp.array(dtype=V)
        tri_edge_joint: wp.array(dtype=wp.int32)
        tri_info: wp.array(dtype=wp.int32)
        mat: wp.array(dtype=MR)
        n_split: int

    @wp.struct
    class SplitViews:
        """One-component views (the same memory) of X, u, v, f_contact, joint_force and the
        material table: what split_step_chunked's SIMD loop reads."""
        X_s: wp.array(dtype=S)
        u_s: wp.array(dtype=S)
        v_s: wp.array(dtype=S)
        f_contact_s: wp.array(dtype=S)
        joint_force_s: wp.array(dtype=S)
        mat_s: wp.array(dtype=S)

    @wp.func
    def amplitude(prog: wp.array(dtype=wp.vec2d), p: int, t: wp.float64):
        """Smooth ramp-and-hold load programme: 0 before start, 1 after start + ramp."""
        start = prog[p][0]
        ramp = prog[p][1]
        a = wp.float64(0.0)
        if t >= start + ramp:
            a = wp.float64(1.0)
        elif t > start:
            a = wp.float64(0.5) * (wp.float64(1.0) - wp.cos(wp.float64(3.141592653589793) * (t - start) / ramp))
        return a

    @wp.func
    def damped_update(m: S, dt: S, alpha: S):
        """(keep, push): v_new = keep v + push f for a free node of mass m [kg/m] (semi-implicit nodal damping)."""
        c = S(0.5) * alpha * dt
        keep = S(1.0)
        push = S(0.0)
        if m > S(0.0):  # massless nodes (rigid bodies) are fully prescribed
            inv = S(1.0) / (S(1.0) + c)  # scalar divisions only (a vector one costs two)
            keep = (S(1.0) - c) * inv
            push = dt / m * inv
        return keep, push

    @wp.func
    def integrate_components(ux: S, uy: S, vx: S, vy: S, m: S, fx: S, fy: S, bc: int, vbx: S, vby: S,
                             dt: S, alpha: S, keep: S, push: S):
        """Advance one node, in components (see integrate_node); returns (u_new, v_new, reaction, damping).

        (keep, push) = damped_update(m, dt, alpha), shared by a triangle's three nodes.
        Components, not wp.vec values: the CPU's chunked split step evaluates it in SIMD.
        """
        vnx = vx * keep + fx * push
        vny = vy * keep + fy * push
        rx = S(0.0)
        ry = S(0.0)
        if bc & BC_X:
            vnx = vbx
            rx = m * (vnx - vx) / dt - fx
        if bc & BC_Y:
            vny = vby
            ry = m * (vny - vy) / dt - fy
        vax = S(0.5) * (vx + vnx)
        vay = S(0.5) * (vy + vny)
        # damping acts on the free components only
        dx = vax * vax
        dy = vay * vay
        if bc & BC_X:
            dx = S(0.0)
        if bc & BC_Y:
            dy = S(0.0)
        damp = alpha * m * (dx + dy) * dt
        return ux + vnx * dt, uy + vny * dt, vnx, vny, rx, ry, damp

    @wp.func
    def integrate_node(u: V, v: V, m: S, f: V, bc: int, vbc: V, dt: S, alpha: S):
        """Advance one node; returns (u_new, v_new, reaction, damping dissipation [J/m]).

        f: every force on the node except nodal damping [N/m]; alpha: mass-proportional
        nodal damping [1/s], applied semi-implicitly (-alpha m v_avg, stable for any alpha).
        Prescribed components take vbc; their reaction is m dv/dt - f. Massless nodes
        (rigid bodies, always fully prescribed) have reaction -f.
        """
        keep, push = damped_update(m, dt, alpha)
        unx, uny, vnx, vny, rx, ry, damp = integrate_components(
            u[0], u[1], v[0], v[1], m, f[0], f[1], bc, vbc[0], vbc[1], dt, alpha, keep, push)
        return V(unx, uny), V(vnx, vny), V(rx, ry), damp

    @wp.func
    def prescribed_velocity(node: int, nbc: NodeBC, t_half: wp.float64):
        bc = nbc.kind[node]
        vbc = V(S(0.0), S(0.0))
        if bc != 0:
            vbc = nbc.vel[node] * S(amplitude(nbc.programs, nbc.prog[node], t_half))
        return bc, vbc

    @wp.func
    def work_components(fex: S, fey: S, fjx: S, fjy: S, fvx: S, fvy: S, fcx: S, fcy: S, rx: S, ry: S,
                        vx: S, vy: S, vnx: S, vny: S, dt: S, damp: S,
                        has_ext: bool, has_viscous: bool, has_contact: bool):
        """(external, joint, damping, contact) work increments of one node this step [J/m].

        fe: external force (loads and gravity), fj: joints, fv: viscous, fc: contact [N/m],
        r: reaction; v, vn: velocity before and after. has_*: whether fe + r, fv, fc can be
        non-zero (the products of the terms that cannot are skipped). In the scalar type: one
        step's increment needs no more digits than its forces have; the running totals are
        float64 (the slots of `work`).
        """
        vax = S(0.5) * (vx + vnx) * dt
        vay = S(0.5) * (vy + vny) * dt
        w_ext = S(0.0)
        if has_ext:
            w_ext = (fex + rx) * vax + (fey + ry) * vay
        w_damp = damp
        if has_viscous:
            w_damp = damp - (fvx * vax + fvy * vay)
        w_contact = S(0.0)
        if has_contact:
            w_contact = -(fcx * vax + fcy * vay)
        return w_ext, -(fjx * vax + fjy * vay), w_damp, w_contact

    @wp.func
    def work_increment(fe: V, fj: V, fv: V, fc: V, r: V, v: V, vn: V, dt: S, damp: S,
                       has_ext: bool, has_viscous: bool, has_contact: bool):
        """work_components() of vectors, as a V4."""
        we, wj, wd, wc = work_components(fe[0], fe[1], fj[0], fj[1], fv[0], fv[1], fc[0], fc[1], r[0], r[1],
                                         v[0], v[1], vn[0], vn[1], dt, damp, has_ext, has_viscous, has_contact)
        return V4(we, wj, wd, wc)

    @wp.func
    def edge_joint_slots(c: int):
        """(slot of the edge's start node, slot of its end node, sign) in joint_force.

        c = tri_edge_joint of the edge, >= 0: 2j (side A: nodes i0, i1 take joint_force[2j],
        [2j + 1]) or 2j + 1 (side B: nodes i2, i3 take -[2j + 1], -[2j]).
        """
        sign = 1 - 2 * (c & 1)
        return c, c + sign, sign

    @wp.func
    def edge_joint_force(joint_force: wp.array(dtype=V), c: int):
        """Joint forces [N/m] on the start and end node of a triangle edge (c = -1: no joint; see edge_joint_slots)."""
        fa = V(S(0.0), S(0.0))
        fb = V(S(0.0), S(0.0))
        if c >= 0:
            a, b, sign = edge_joint_slots(c)
            fa = joint_force[a] * S(sign)
            fb = joint_force[b] * S(sign)
        return fa, fb

    @wp.func
    def edge_joint_components(joint_force_s: wp.array(dtype=S), c: int):
        """edge_joint_force() from the one-component view of joint_force: (fa_x, fa_y, fb_x, fb_y)."""
        fax = S(0.0)
        fay = S(0.0)
        fbx = S(0.0)
        fby = S(0.0)
        if c >= 0:
            a, b, sign = edge_joint_slots(c)
            fax = joint_force_s[2 * a] * S(sign)
            fay = joint_force_s[2 * a + 1] * S(sign)
            fbx = joint_force_s[2 * b] * S(sign)
            fby = joint_force_s[2 * b + 1] * S(sign)
        return fax, fay, fbx, fby

    @wp.func
    def flag_blowup(status: wp.array(dtype=wp.int32), kind: int, step: int, where: int):
        old = wp.atomic_min(status, 1, step)
        if old > step:
            status[0] = kind
            status[2] = where

    @wp.func
    def finite(x: S):
        """wp.isfinite by a comparison: NaN compares false, inf exceeds the largest finite value.

        On the CPU wp.isfinite is a call into the C library, and the registers it clobbers
        made the four checks per node a large share of split_step's time there
        (measured: studies/bench_core/README.md (finite)).
        """
        return wp.abs(x) <= S(largest)

    @wp.func
    def node_status(unx: S, uny: S, vnx: S, vny: S, dt: S, h2_num: S, h2_den: S):
        """STATUS_OK, or what went wrong at a node after its step.

        STATUS_NONFINITE: u or v is not finite; STATUS_RUNAWAY: |v| dt > h/2, a node crossing
        half its element in one step (the integration is unstable), with h^2 = h2_num/h2_den
        (split triangles pass (2 A0)^2 and their longest edge^2: no square root, no division).
        """
        kind = STATUS_OK
        if not (finite(unx) and finite(uny) and finite(vnx) and finite(vny)):
            kind = STATUS_NONFINITE
        elif (vnx * vnx + vny * vny) * (dt * dt) * h2_den > S(0.25) * h2_num:
            kind = STATUS_RUNAWAY
        return kind

    @wp.kernel(enable_backward=False, module="unique")
    def apply_loads(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        load_nodes: wp.array(dtype=wp.vec2i),
        load_kind: wp.array(dtype=wp.int32),
        load_value: wp.array(dtype=V),
        load_prog: wp.array(dtype=wp.int32),
        prog: wp.array(dtype=wp.vec2d),
        clock: Clock,
        f_ext: wp.array(dtype=V),
    ):
        """Nodal forces, edge tractions and follower pressures at time t_n into f_ext."""
        i = wp.tid()
        nd = load_nodes[i]
        amp = S(amplitude(prog, load_prog[i], clock.time[0]))
        val = load_value[i] * amp
        kind = load_kind[i]
        if kind == LOAD_NODAL:
            wp.atomic_add(f_ext, nd[0], val)
            return
        a = nd[0]
        b = nd[1]
        f = V(S(0.0), S(0.0))
        if kind == LOAD_TRACTION:
            f = val * (S(0.5) * wp.length(X[b] - X[a]))
        else:
            e = (X[b] - X[a]) + (u[b] - u[a])
            f = cst.perp_out(e) * (S(-0.5) * val[0])
        wp.atomic_add(f_ext, a, f)
        wp.atomic_add(f_ext, b, f)

    @wp.func
    def triangle_update(
        u0x: S, u0y: S, u1x: S, u1y: S, u2x: S, u2y: S,
        v0x: S, v0y: S, v1x: S, v1y: S, v2x: S, v2y: S,
        fe0x: S, fe0y: S, fe1x: S, fe1y: S, fe2x: S, fe2y: S,
        fv0x: S, fv0y: S, fv1x: S, fv1y: S, fv2x: S, fv2y: S, det: S, l2: S, density: S, visc: S,
        fj0x: S, fj0y: S, fj1x: S, fj1y: S, fj2x: S, fj2y: S,
        fx0x: S, fx0y: S, fx1x: S, fx1y: S, fx2x: S, fx2y: S,
        fc0x: S, fc0y: S, fc1x: S, fc1y: S, fc2x: S, fc2y: S,
        bc0: int, bc1: int, bc2: int, vb0x: S, vb0y: S, vb1x: S, vb1y: S, vb2x: S, vb2y: S,
        gx: S, gy: S, dt: S, alpha: S, has_ext: bool, has_contact: bool, track_work: bool,
    ):
        """The step of one split triangle's three nodes, in components: the physics of split_step.

        Inputs per node k: displacement u [m], velocity v [m/s], the triangle's elastic and
        viscous forces fe, fv (cst.element_forces_components, with its det = 2 A0 and l2),
        and the forces [N/m] of its joints fj, loads fx and contact fc; bc, vb its prescribed
        components and velocity; density, visc: the material's. gravity g [m/s^2]. Returns
        (u_new (6), v_new (6), reaction (6), status, work increments (external, joint,
        damping, contact) [J/m], 0 unless track_work). A pure function of scalars:
        split_step and the CPU's split_step_chunked (which evaluates it in SIMD) read and
        store around it.
        """
        m = density * (S(0.5) * det) / S(3.0)
        mgx = gx * m
        mgy = gy * m
        keep, push = damped_update(m, dt, alpha)
        un0x, un0y, vn0x, vn0y, r0x, r0y, d0 = integrate_components(
            u0x, u0y, v0x, v0y, m, fe0x + fv0x + fj0x + fx0x + fc0x + mgx, fe0y + fv0y + fj0y + fx0y + fc0y + mgy,
            bc0, vb0x, vb0y, dt, alpha, keep, push)
        un1x, un1y, vn1x, vn1y, r1x, r1y, d1 = integrate_components(
            u1x, u1y, v1x, v1y, m, fe1x + fv1x + fj1x + fx1x + fc1x + mgx, fe1y + fv1y + fj1y + fx1y + fc1y + mgy,
            bc1, vb1x, vb1y, dt, alpha, keep, push)
        un2x, un2y, vn2x, vn2y, r2x, r2y, d2 = integrate_components(
            u2x, u2y, v2x, v2y, m, fe2x + fv2x + fj2x + fx2x + fc2x + mgx, fe2y + fv2y + fj2y + fx2y + fc2y + mgy,
            bc2, vb2x, vb2y, dt, alpha, keep, push)
        # the first node that went wrong (h^2 = det^2 / l2: the triangle's smallest altitude)
        kind = node_status(un0x, un0y, vn0x, vn0y, dt, det * det, l2)
        if kind == STATUS_OK:
            kind = node_status(un1x, un1y, vn1x, vn1y, dt, det * det, l2)
        if kind == STATUS_OK:
            kind = node_status(un2x, un2y, vn2x, vn2y, dt, det * det, l2)
        we = S(0.0)
        wj = S(0.0)
        wd = S(0.0)
        wc = S(0.0)
        if track_work:
            # the products of terms that are zero here are skipped (on the CPU the work
            # accounting was a large share of split_step)
            # measured: studies/bench_core/README.md (triangle_update work)
            visc_on = visc != S(0.0)
            we, wj, wd, wc = work_components(fx0x + mgx, fx0y + mgy, fj0x, fj0y, fv0x, fv0y, fc0x, fc0y, r0x, r0y,
                                             v0x, v0y, vn0x, vn0y, dt, d0, has_ext, visc_on, has_contact)
            we1, wj1, wd1, wc1 = work_components(fx1x + mgx, fx1y + mgy, fj1x, fj1y, fv1x, fv1y, fc1x, fc1y, r1x, r1y,
                                                 v1x, v1y, vn1x, vn1y, dt, d1, has_ext, visc_on, has_contact)
            we2, wj2, wd2, wc2 = work_components(fx2x + mgx, fx2y + mgy, fj2x, fj2y, fv2x, fv2y, fc2x, fc2y, r2x, r2y,
                                                 v2x, v2y, vn2x, vn2y, dt, d2, has_ext, visc_on, has_contact)
            we = (we + we1) + we2
            wj = (wj + wj1) + wj2
            wd = (wd + wd1) + wd2
            wc = (wc + wc1) + wc2
        return (un0x, un0y, un1x, un1y, un2x, un2y, vn0x, vn0y, vn1x, vn1y, vn2x, vn2y,
                r0x, r0y, r1x, r1y, r2x, r2y, kind, we, wj, wd, wc)

    @wp.func
    def split_triangle_with(t: int, own: bool, u_in: wp.array(dtype=V), fj0: V, fj1: V, fj2: V, mesh: SplitMesh,
                            st: StepState, nbc: NodeBC, clock: Clock, p: StepParams):
        """Step split triangle t (own: store its results; False for split_step's padding lanes)
        with the forces fj0, fj1, fj2 [N/m] of its joints on its nodes.

        Reads its nodes' u from u_in (st.u in split_step; the fused step's other buffer),
        their v, its material, loads, contact forces and prescribed velocities, runs
        triangle_update, stores u (into st.u), v (reactions where prescribed), clears the
        forces it read and flags a blow-up. Returns the work increment (a V4; 0 unless own
        and track_work).
        """
        X = mesh.X
        tri_info = mesh.tri_info
        mat = mesh.mat
        u = st.u
        v = st.v
        f_ext = st.f_ext
        f_contact = st.f_contact
        reaction = st.reaction
        status = st.status
        dt = p.dt
        gravity = p.gravity
        alpha = p.alpha
        track_work = p.track_work
        has_contact = p.has_contact
        n0 = 3 * t
        n1 = n0 + 1
        n2 = n0 + 2
        X0 = X[n0]
        X1 = X[n1]
        X2 = X[n2]
        u0 = u_in[n0]
        u1 = u_in[n1]
        u2 = u_in[n2]
        v0 = v[n0]
        v1 = v[n1]
        v2 = v[n2]
        info = tri_info[t]
        props = mat[info >> TRI_MATERIAL_SHIFT]
        fx0 = V(S(0.0), S(0.0))
        fx1 = V(S(0.0), S(0.0))
        fx2 = V(S(0.0), S(0.0))
        flags = info & TRI_FLAGS
        if not own:
            flags = 0  # a padding lane: reads no loads, so clears none
        if flags & TRI_HAS_LOAD:  # read (and below clear) only where loads land: most triangles carry none
            fx0 = f_ext[n0]
            fx1 = f_ext[n1]
            fx2 = f_ext[n2]
        fc0 = V(S(0.0), S(0.0))
        fc1 = V(S(0.0), S(0.0))
        fc2 = V(S(0.0), S(0.0))
        if has_contact != 0 and own:
            fc0 = f_contact[n0]
            fc1 = f_contact[n1]
            fc2 = f_contact[n2]
        bc0 = int(0)
        bc1 = int(0)
        bc2 = int(0)
        vb0 = V(S(0.0), S(0.0))
        vb1 = V(S(0.0), S(0.0))
        vb2 = V(S(0.0), S(0.0))
        if flags & TRI_HAS_BC:
            t_half = clock.time[0] + wp.float64(0.5) * wp.float64(dt)
            bc0, vb0 = prescribed_velocity(n0, nbc, t_half)
            bc1, vb1 = prescribed_velocity(n1, nbc, t_half)
            bc2, vb2 = prescribed_velocity(n2, nbc, t_half)
        (fe0x, fe0y, fe1x, fe1y, fe2x, fe2y, fv0x, fv0y, fv1x, fv1y, fv2x, fv2y, det, l2) = \
            cst.element_forces_components(X1[0] - X0[0], X1[1] - X0[1], X2[0] - X0[0], X2[1] - X0[1],
                                          u1[0] - u0[0], u1[1] - u0[1], u2[0] - u0[0], u2[1] - u0[1],
                                          v1[0] - v0[0], v1[1] - v0[1], v2[0] - v0[0], v2[1] - v0[1],
                                          props[MAT_LAMBDA], props[MAT_MU], props[MAT_VISCOSITY])
        ext = flags != 0 or gravity[0] != S(0.0) or gravity[1] != S(0.0)
        (un0x, un0y, un1x, un1y, un2x, un2y, vn0x, vn0y, vn1x, vn1y, vn2x, vn2y,
         r0x, r0y, r1x, r1y, r2x, r2y, kind, we, wj, wd, wc) = triangle_update(
            u0[0], u0[1], u1[0], u1[1], u2[0], u2[1], v0[0], v0[1], v1[0], v1[1], v2[0], v2[1],
            fe0x, fe0y, fe1x, fe1y, fe2x, fe2y, fv0x, fv0y, fv1x, fv1y, fv2x, fv2y, det, l2,
            props[MAT_DENSITY], props[MAT_VISCOSITY],
            fj0[0], fj0[1], fj1[0], fj1[1], fj2[0], fj2[1], fx0[0], fx0[1], fx1[0], fx1[1], fx2[0], fx2[1],
            fc0[0], fc0[1], fc1[0], fc1[1], fc2[0], fc2[1],
            bc0, bc1, bc2, vb0[0], vb0[1], vb1[0], vb1[1], vb2[0], vb2[1],
            gravity[0], gravity[1], dt, alpha, ext, has_contact != 0, track_work != 0 and own)
        # The stores come after every input is loaded: the arrays may alias as far as the
        # compiler knows, so a load behind a store waits for it. Clearing f_contact where it
        # was read made split_step much slower in a fractured scene. Only the work slot's
        # read-modify-write (one lane per block) follows.
        # measured: studies/bench_core/README.md (split_triangle store order)
        if own:
            u[n0] = V(un0x, un0y)
            u[n1] = V(un1x, un1y)
            u[n2] = V(un2x, un2y)
            v[n0] = V(vn0x, vn0y)
            v[n1] = V(vn1x, vn1y)
            v[n2] = V(vn2x, vn2y)
            if flags & TRI_HAS_BC:
                reaction[n0] = V(r0x, r0y)
                reaction[n1] = V(r1x, r1y)
                reaction[n2] = V(r2x, r2y)
            if flags & TRI_HAS_LOAD:
                f_ext[n0] = V(S(0.0), S(0.0))
                f_ext[n1] = V(S(0.0), S(0.0))
                f_ext[n2] = V(S(0.0), S(0.0))
            if has_contact != 0:
                f_contact[n0] = V(S(0.0), S(0.0))
                f_contact[n1] = V(S(0.0), S(0.0))
                f_contact[n2] = V(S(0.0), S(0.0))
            if kind != STATUS_OK:
                flag_blowup(status, kind, clock.step[0], t)
        return V4(we, wj, wd, wc)

    @wp.func
    def triangle_joint_forces(joint_force: wp.array(dtype=V), tri_edge_joint: wp.array(dtype=wp.int32), n0: int):
        """The forces [N/m] of the joints on the edges of the split triangle with nodes n0, n0 + 1,
        n0 + 2 on those nodes (edge k runs from node k to k + 1), from joint_force."""
        fj0, fj1 = edge_joint_force(joint_force, tri_edge_joint[n0])
        fj1b, fj2 = edge_joint_force(joint_force, tri_edge_joint[n0 + 1])
        fj2b, fj0b = edge_joint_force(joint_force, tri_edge_joint[n0 + 2])
        return fj0 + fj0b, fj1 + fj1b, fj2 + fj2b

    @wp.func
    def split_triangle(t: int, own: bool, mesh: SplitMesh, st: StepState, nbc: NodeBC, clock: Clock, p: StepParams):
        """Step split triangle t (own: store its results; False for split_step's padding lanes).

        Its joints' forces come from st.joint_force (joint_forces' output); the rest is
        split_triangle_with, which reads and writes st.u.
        """
        fj0, fj1, fj2 = triangle_joint_forces(st.joint_force, mesh.tri_edge_joint, 3 * t)
        return split_triangle_with(t, own, st.u, fj0, fj1, fj2, mesh, st, nbc, clock, p)

    @wp.func
    def add_block_work(w: V4, lane: int, st: StepState, p: StepParams):
        """Add the work increments w of a block's lanes (one per triangle) to its slot of st.work.

        Every lane of the block must call it: the sum is a tile reduction over the block."""
        if p.track_work != 0:  # uniform over the launch, so every lane of a block reaches the sum
            block_sum = wp.tile_sum(wp.tile(w, preserve_type=True))[0]
            if lane % wp.block_dim() == 0:
                slot = lane // SPLIT_BLOCK
                work = st.work
                work[slot] = work[slot] + wp.vec4d(block_sum)

    @wp.kernel(enable_backward=False, module="unique", launch_bounds=SPLIT_BOUNDS)
    def split_step(mesh: SplitMesh, st: StepState, nbc: NodeBC, clock: Clock, p: StepParams):
        """One step of a split triangle: CST + its joints' forces + integration of its nodes.

        One thread per triangle (the CUDA form; the CPU runs split_step_chunked). Launched
        over n_split rounded up to whole blocks: the lanes past the end redo the last
        triangle and store nothing (every lane must reach the block's work sum).

        Registers (sm_90, float32): above 128 per thread only one block of 256 threads fits
        on an SM, and split_step then takes much longer. Small source edits move the count
        across 128, so the float32 kernel is compiled with launch_bounds=(SPLIT_BLOCK, 2),
        which caps it at 128: this source needs a few more and spills a little under the
        cap, and is no slower for it than the unbounded code under 128 before it. float64
        needs far more than 128 with or without the bound (one block per SM either way) and
        is left unbounded. `studies/bench_core/cuda_registers.py` prints the counts without
        a GPU; measured: studies/bench_core/README.md (split_step registers).
        """
        lane = wp.tid()
        n_split = mesh.n_split
        t = wp.min(lane, n_split - 1)
        w = split_triangle(t, lane < n_split, mesh, st, nbc, clock, p)
        add_block_work(w, lane, st, p)

    @wp.kernel(enable_backward=False, module="unique")
    def split_step_chunked(mesh: SplitMesh, st: StepState, nbc: NodeBC, clock: Clock, p: StepParams,
                           views: SplitViews):
        """split_step for the CPU: one thread per SPLIT_CHUNK triangles, the common case in SIMD.

        The same results as split_step, bit for bit (tests/test_step_chunked.py). As in
        joints.joint_forces_chunked: the first loop reads one-component views (`*_s`) and
        runs triangle_update for every triangle of the chunk as if it had no prescribed
        node and no load (no wp.vec value, stores to local memory only: LLVM vectorizes it);
        the second, scalar, stores the results of those that have neither and sends the
        others through split_triangle. Work increments go to the slot of the triangle's
        SPLIT_BLOCK in triangle order, as split_step adds them on the CPU.
        """
        base = wp.tid() * SPLIT_CHUNK
        tri_edge_joint = mesh.tri_edge_joint
        tri_info = mesh.tri_info
        n_split = mesh.n_split
        u = st.u
        v = st.v
        f_contact = st.f_contact
        work = st.work
        status = st.status
        X_s = views.X_s
        u_s = views.u_s
        v_s = views.v_s
        f_contact_s = views.f_contact_s
        joint_force_s = views.joint_force_s
        mat_s = views.mat_s
        gravity = p.gravity
        dt = p.dt
        alpha = p.alpha
        c_un0x = ChunkS()
        c_un0y = ChunkS()
        c_un1x = ChunkS()
        c_un1y = ChunkS()
        c_un2x = ChunkS()
        c_un2y = ChunkS()
        c_vn0x = ChunkS()
        c_vn0y = ChunkS()
        c_vn1x = ChunkS()
        c_vn1y = ChunkS()
        c_vn2x = ChunkS()
        c_vn2y = ChunkS()
        c_we = ChunkS()
        c_wj = ChunkS()
        c_wd = ChunkS()
        c_wc = ChunkS()
        c_kind = ChunkI()
        gx = gravity[0]
        gy = gravity[1]
        ext = gx != S(0.0) or gy != S(0.0)
        contact_on = p.has_contact != 0
        tracking = p.track_work != 0
        zero = S(0.0)
        for k in range(SPLIT_CHUNK):
            t = wp.min(base + k, n_split - 1)  # the last chunk's tail repeats the last triangle
            b = 6 * t  # first component of node 3t in the views
            r = MAT_COLUMNS * (tri_info[t] >> TRI_MATERIAL_SHIFT)
            X0x = X_s[b]
            X0y = X_s[b + 1]
            u0x = u_s[b]
            u0y = u_s[b + 1]
            v0x = v_s[b]
            v0y = v_s[b + 1]
            (fe0x, fe0y, fe1x, fe1y, fe2x, fe2y, fv0x, fv0y, fv1x, fv1y, fv2x, fv2y, det, l2) = \
                cst.element_forces_components(X_s[b + 2] - X0x, X_s[b + 3] - X0y, X_s[b + 4] - X0x, X_s[b + 5] - X0y,
                                              u_s[b + 2] - u0x, u_s[b + 3] - u0y, u_s[b + 4] - u0x, u_s[b + 5] - u0y,
                                              v_s[b + 2] - v0x, v_s[b + 3] - v0y, v_s[b + 4] - v0x, v_s[b + 5] - v0y,
                                              mat_s[r + MAT_LAMBDA], mat_s[r + MAT_MU], mat_s[r + MAT_VISCOSITY])
            fj0x, fj0y, fj1x, fj1y = edge_joint_components(joint_force_s, tri_edge_joint[3 * t])
            fj1bx, fj1by, fj2x, fj2y = edge_joint_components(joint_force_s, tri_edge_joint[3 * t + 1])
            fj2bx, fj2by, fj0bx, fj0by = edge_joint_components(joint_force_s, tri_edge_joint[3 * t + 2])
            fc0x = zero
            fc0y = zero
            fc1x = zero
            fc1y = zero
            fc2x = zero
            fc2y = zero
            if contact_on:
                fc0x = f_contact_s[b]
                fc0y = f_contact_s[b + 1]
                fc1x = f_contact_s[b + 2]
                fc1y = f_contact_s[b + 3]
                fc2x = f_contact_s[b + 4]
                fc2y = f_contact_s[b + 5]
            (un0x, un0y, un1x, un1y, un2x, un2y, vn0x, vn0y, vn1x, vn1y, vn2x, vn2y,
             r0x, r0y, r1x, r1y, r2x, r2y, kind, we, wj, wd, wc) = triangle_update(
                u0x, u0y, u_s[b + 2], u_s[b + 3], u_s[b + 4], u_s[b + 5],
                v0x, v0y, v_s[b + 2], v_s[b + 3], v_s[b + 4], v_s[b + 5],
                fe0x, fe0y, fe1x, fe1y, fe2x, fe2y, fv0x, fv0y, fv1x, fv1y, fv2x, fv2y, det, l2,
                mat_s[r + MAT_DENSITY], mat_s[r + MAT_VISCOSITY],
                fj0x + fj0bx, fj0y + fj0by, fj1x + fj1bx, fj1y + fj1by, fj2x + fj2bx, fj2y + fj2by,
                zero, zero, zero, zero, zero, zero, fc0x, fc0y, fc1x, fc1y, fc2x, fc2y,
                0, 0, 0, zero, zero, zero, zero, zero, zero, gx, gy, dt, alpha, ext, contact_on, tracking)
            c_un0x[k] = un0x
            c_un0y[k] = un0y
            c_un1x[k] = un1x
            c_un1y[k] = un1y
            c_un2x[k] = un2x
            c_un2y[k] = un2y
            c_vn0x[k] = vn0x
            c_vn0y[k] = vn0y
            c_vn1x[k] = vn1x
            c_vn1y[k] = vn1y
            c_vn2x[k] = vn2x
            c_vn2y[k] = vn2y
            c_we[k] = we
            c_wj[k] = wj
            c_wd[k] = wd
            c_wc[k] = wc
            c_kind[k] = kind
        for k in range(SPLIT_CHUNK):
            t = base + k
            if t < n_split:
                w = V4()
                if (tri_info[t] & TRI_FLAGS) == 0:
                    n0 = 3 * t
                    u[n0] = V(c_un0x[k], c_un0y[k])
                    u[n0 + 1] = V(c_un1x[k], c_un1y[k])
                    u[n0 + 2] = V(c_un2x[k], c_un2y[k])
                    v[n0] = V(c_vn0x[k], c_vn0y[k])
                    v[n0 + 1] = V(c_vn1x[k], c_vn1y[k])
                    v[n0 + 2] = V(c_vn2x[k], c_vn2y[k])
                    if contact_on:
                        f_contact[n0] = V(zero, zero)
                        f_contact[n0 + 1] = V(zero, zero)
                        f_contact[n0 + 2] = V(zero, zero)
                    if c_kind[k] != STATUS_OK:
                        flag_blowup(status, c_kind[k], clock.step[0], t)
                    w = V4(c_we[k], c_wj[k], c_wd[k], c_wc[k])
                else:  # a prescribed node or a load: the scalar path
                    w = split_triangle(t, True, mesh, st, nbc, clock, p)
                if tracking:
                    slot = t // SPLIT_BLOCK
                    work[slot] = work[slot] + wp.vec4d(w)

    @wp.kernel(enable_backward=False, module="unique")
    def corner_forces(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        mat: wp.array(dtype=MR),
        corner_elastic: wp.array(dtype=V),
        corner_viscous: wp.array(dtype=V),
    ):
        """Element forces of triangles on shared nodes into a per-corner buffer."""
        t = wp.tid()
        nd = tri_nodes[t]
        X0 = X[nd[0]]
        u0 = u[nd[0]]
        v0 = v[nd[0]]
        props = mat[tri_material[t]]
        fe0, fe1, fe2, fv0, fv1, fv2, A0, h = cst.element_forces(
            X[nd[1]] - X0, X[nd[2]] - X0, u[nd[1]] - u0, u[nd[2]] - u0, v[nd[1]] - v0, v[nd[2]] - v0,
            props[MAT_LAMBDA], props[MAT_MU], props[MAT_VISCOSITY],
        )
        corner_elastic[3 * t + 0] = fe0
        corner_elastic[3 * t + 1] = fe1
        corner_elastic[3 * t + 2] = fe2
        corner_viscous[3 * t + 0] = fv0
        corner_viscous[3 * t + 1] = fv1
        corner_viscous[3 * t + 2] = fv2

    @wp.kernel(enable_backward=False, module="unique")
    def shared_node_step(
        nodes: wp.array(dtype=wp.int32),
        corner_start: wp.array(dtype=wp.int32),
        corners: wp.array(dtype=wp.int32),
        corner_elastic: wp.array(dtype=V),
        corner_viscous: wp.array(dtype=V),
        mass: wp.array(dtype=S),
        h_node: wp.array(dtype=S),
        work_offset: int,
        st: StepState,
        nbc: NodeBC,
        clock: Clock,
        p: StepParams,
    ):
        """Gather the corner forces of a shared node and integrate it (its work into slot work_offset + i)."""
        u, v, f_ext, f_contact = st.u, st.v, st.f_ext, st.f_contact
        dt, alpha, has_contact = p.dt, p.alpha, p.has_contact
        i = wp.tid()
        n = nodes[i]
        fe = V(S(0.0), S(0.0))
        fv = V(S(0.0), S(0.0))
        for k in range(corner_start[i], corner_start[i + 1]):
            fe += corner_elastic[corners[k]]
            fv += corner_viscous[corners[k]]
        m = mass[i]
        g = p.gravity * m
        fx = f_ext[n]
        fc = V(S(0.0), S(0.0))
        if has_contact != 0:
            fc = f_contact[n]
        bc, vbc = prescribed_velocity(n, nbc, clock.time[0] + wp.float64(0.5) * wp.float64(dt))
        step = clock.step[0]
        h = h_node[i]
        v0 = v[n]
        un, vn, r, d = integrate_node(u[n], v0, m, fe + fv + fx + fc + g, bc, vbc, dt, alpha)
        # the stores after every input is loaded (see split_step)
        u[n] = un
        v[n] = vn
        f_ext[n] = V(S(0.0), S(0.0))
        if has_contact != 0:
            f_contact[n] = V(S(0.0), S(0.0))
        if bc != 0:
            reaction = st.reaction
            reaction[n] = r
        if p.track_work != 0:
            zero = V(S(0.0), S(0.0))
            work = st.work
            work[work_offset + i] = work[work_offset + i] + wp.vec4d(
                work_increment(fx + g, zero, fv, fc, r, v0, vn, dt, d, True, True, has_contact != 0))
        kind = node_status(un[0], un[1], vn[0], vn[1], dt, h * h, S(1.0))
        if kind != STATUS_OK:
            flag_blowup(st.status, kind, step, -1 - n)

    @wp.kernel(enable_backward=False, module="unique")
    def advance_clock(clock: Clock, dt: S):
        time = clock.time
        step = clock.step
        time[0] = time[0] + wp.float64(dt)
        step[0] = step[0] + 1

    # the same source with float atomics made order-fixed on CUDA (Warp's deterministic
    # mode: records sorted and reduced after the kernel); a few loads per node, so cheap
    apply_loads_deterministic = wp.kernel(
        apply_loads.func, name="apply_loads_deterministic", enable_backward=False, module="unique",
        module_options={"deterministic": wp.DeterministicMode.RUN_TO_RUN})

    # --- argument structs and launch wrappers (the Solver's step) ---------------------------
    def node_bc(model, control):
        """The NodeBC of a Model with the prescribed velocities of its Control."""
        return fill(NodeBC, kind=control.node_bc, vel=control.node_bc_vel, prog=model.node_bc_prog,
                    programs=model.programs)

    def clock(state):
        """The Clock of a State."""
        return fill(Clock, time=state.clock_time, step=state.clock_step)

    def step_state(state):
        """The StepState of a State."""
        return fill(StepState, u=state.u, v=state.v, f_ext=state.f_ext, f_contact=state.f_contact,
                    joint_force=state.joint_force, work=state.work, reaction=state.reaction, status=state.status)

    def step_params(dt: float, gravity, alpha: float, track_work: bool, has_contact: bool):
        """The StepParams: dt [s], gravity (gx, gy) [m/s^2], nodal damping [1/s], flags."""
        return fill(StepParams, dt=S(dt), gravity=V(S(gravity[0]), S(gravity[1])), alpha=S(alpha),
                    track_work=int(bool(track_work)), has_contact=int(bool(has_contact)))

    def split_mesh(model, control):
        """The SplitMesh of a Model, with the material and flags of its Control (tri_info)."""
        return fill(SplitMesh, X=model.X, tri_edge_joint=model.tri_edge_joint, tri_info=control.tri_info,
                    mat=model.mat, n_split=model.n_split)

    def split_views(views: dict):
        """The SplitViews of the one-component views `views` (by name: X, u, v, f_contact,
        joint_force, mat)."""
        return fill(SplitViews, X_s=views["X"], u_s=views["u"], v_s=views["v"], f_contact_s=views["f_contact"],
                    joint_force_s=views["joint_force"], mat_s=views["mat"])

    def launch_loads(model, state, clk, device, deterministic=False):
        """apply_loads (its order-fixed form if deterministic) over the model's loads, at clk's time."""
        kernel = apply_loads_deterministic if deterministic else apply_loads
        wp.launch(kernel, model.n_loads, device=device, inputs=[
            model.X, state.u, model.load_nodes, model.load_kind, model.load_value, model.load_prog, model.programs,
            clk, state.f_ext])

    def launch_corner_forces(model, state, corner_elastic, corner_viscous, device):
        """corner_forces of the continuous triangles into the two corner buffers."""
        wp.launch(corner_forces, model.n_continuous, device=device, inputs=[
            model.X, state.u, state.v, model.cont_tri, model.cont_mat, model.mat, corner_elastic, corner_viscous])

    def launch_split_step(mesh, st, nbc, clk, p, device, views=None):
        """split_step over mesh's split triangles (whole blocks of SPLIT_BLOCK on CUDA), or with
        views (a SplitViews; the CPU) split_step_chunked: the same results."""
        n = mesh.n_split
        if views is not None:
            wp.launch(split_step_chunked, -(-n // SPLIT_CHUNK), device=device, inputs=[mesh, st, nbc, clk, p, views])
        else:
            launch_split_blocks(split_step, n, [mesh, st, nbc, clk, p], device)

    def launch_split_blocks(kernel, n_split: int, inputs, device):
        """A one-thread-per-split-triangle kernel (split_step's form, with add_block_work) over
        n_split rounded up to whole blocks of SPLIT_BLOCK on CUDA; on the CPU a block is one lane."""
        block = SPLIT_BLOCK if device.is_cuda else 1
        wp.launch(kernel, -(-n_split // block) * block, block_dim=block, device=device, inputs=inputs)

    def launch_shared_node_step(model, corner_elastic, corner_viscous, st, nbc, clk, p, device):
        """shared_node_step over the model's shared nodes (work slots after the split ones)."""
        wp.launch(shared_node_step, model.n_shared_nodes, device=device, inputs=[
            model.shared_nodes, model.corner_start, model.corners, corner_elastic, corner_viscous,
            model.shared_mass, model.shared_h, model.n_split_work_slots, st, nbc, clk, p])

    def launch_clock(clk, dt: float, device):
        """advance_clock by dt [s]."""
        wp.launch(advance_clock, 1, device=device, inputs=[clk, S(dt)])

    return types.SimpleNamespace(
        NodeBC=NodeBC,
        Clock=Clock,
        StepParams=StepParams,
        StepState=StepState,
        SplitMesh=SplitMesh,
        SplitViews=SplitViews,
        node_bc=node_bc,
        clock=clock,
        step_state=step_state,
        step_params=step_params,
        split_mesh=split_mesh,
        split_views=split_views,
        launch_loads=launch_loads,
        launch_corner_forces=launch_corner_forces,
        launch_split_step=launch_split_step,
        launch_split_blocks=launch_split_blocks,
        launch_shared_node_step=launch_shared_node_step,
        launch_clock=launch_clock,
        amplitude=amplitude,
        split_triangle_with=split_triangle_with,
        add_block_work=add_block_work,
        SPLIT_BOUNDS=SPLIT_BOUNDS,
        integrate_node=integrate_node,
        apply_loads=apply_loads,
        apply_loads_deterministic=apply_loads_deterministic,
        split_step=split_step,
        split_step_chunked=split_step_chunked,
        corner_forces=corner_forces,
        shared_node_step=shared_node_step,
        advance_clock=advance_clock,
    )
