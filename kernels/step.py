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

from .cst import MAT_DENSITY, MAT_LAMBDA, MAT_MU, MAT_VISCOSITY, make_cst, material_row

# Bits of node_bc: which velocity components are prescribed.
BC_X = 1
BC_Y = 2
# Bits of tri_flags.
TRI_HAS_BC = 1  # a node of the triangle has a prescribed velocity component
TRI_HAS_LOAD = 2  # a node of the triangle receives external loads (f_ext)
# split_step reads a triangle's material and flags as one int32 (tri_info):
# flags | material << TRI_MATERIAL_SHIFT.
TRI_MATERIAL_SHIFT = 2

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


def make_step(scalar):
    """Step kernels for one float type."""
    S = scalar
    V = wp.types.vector(2, S)
    V4 = wp.types.vector(4, S)
    MR = material_row(S)
    cst = make_cst(S)
    largest = float(np.finfo(np.float32 if S == wp.float32 else np.float64).max)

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
    def integrate_node(u: V, v: V, m: S, f: V, bc: int, vbc: V, dt: S, alpha: S):
        """Advance one node; returns (u_new, v_new, reaction, damping dissipation [J/m]).

        f: every force on the node except nodal damping [N/m]; alpha: mass-proportional
        nodal damping [1/s], applied semi-implicitly (-alpha m v_avg, stable for any alpha).
        Prescribed components take vbc; their reaction is m dv/dt - f. Massless nodes
        (rigid bodies, always fully prescribed) have reaction -f.
        """
        c = S(0.5) * alpha * dt
        vn = v
        if m > S(0.0):  # massless nodes (rigid bodies) are fully prescribed
            inv = S(1.0) / (S(1.0) + c)  # scalar divisions only (a vector one costs two)
            vn = v * ((S(1.0) - c) * inv) + f * (dt / m * inv)
        r = V(S(0.0), S(0.0))
        if bc & BC_X:
            vn = V(vbc[0], vn[1])
            r = V(m * (vn[0] - v[0]) / dt - f[0], r[1])
        if bc & BC_Y:
            vn = V(vn[0], vbc[1])
            r = V(r[0], m * (vn[1] - v[1]) / dt - f[1])
        vavg = S(0.5) * (v + vn)
        free = V(S(1.0), S(1.0))
        if bc & BC_X:
            free = V(S(0.0), free[1])
        if bc & BC_Y:
            free = V(free[0], S(0.0))
        damp = alpha * m * (vavg[0] * vavg[0] * free[0] + vavg[1] * vavg[1] * free[1]) * dt
        return u + vn * dt, vn, r, damp

    @wp.func
    def prescribed_velocity(
        node: int, node_bc: wp.array(dtype=wp.int32), node_bc_vel: wp.array(dtype=V),
        node_bc_prog: wp.array(dtype=wp.int32), prog: wp.array(dtype=wp.vec2d), t_half: wp.float64,
    ):
        bc = node_bc[node]
        vbc = V(S(0.0), S(0.0))
        if bc != 0:
            vbc = node_bc_vel[node] * S(amplitude(prog, node_bc_prog[node], t_half))
        return bc, vbc

    @wp.func
    def work_increment(fe: V, fj: V, fv: V, fc: V, r: V, v: V, vn: V, dt: S, damp: S,
                       has_ext: bool, has_viscous: bool, has_contact: bool):
        """(external, joint, damping, contact) work increments of one node this step [J/m].

        has_*: whether fe + r, fv, fc can be non-zero (the dot products of the terms that
        cannot are skipped). In the scalar type: one step's increment needs no more digits
        than its forces have; the running totals are float64 (the slots of `work`).
        """
        va = S(0.5) * (v + vn) * dt
        w_ext = S(0.0)
        if has_ext:
            w_ext = wp.dot(fe + r, va)
        w_damp = damp
        if has_viscous:
            w_damp = damp - wp.dot(fv, va)
        w_contact = S(0.0)
        if has_contact:
            w_contact = -wp.dot(fc, va)
        return V4(w_ext, -wp.dot(fj, va), w_damp, w_contact)

    @wp.func
    def edge_joint_force(joint_force: wp.array(dtype=V), c: int):
        """Joint forces [N/m] on the start and end node of a triangle edge.

        c = tri_edge_joint of the edge: -1 (no joint), 2j (side A: nodes i0, i1 take
        joint_force[2j], [2j + 1]) or 2j + 1 (side B: nodes i2, i3 take -[2j + 1], -[2j]).
        """
        fa = V(S(0.0), S(0.0))
        fb = V(S(0.0), S(0.0))
        if c >= 0:
            sign = 1 - 2 * (c & 1)
            fa = joint_force[c] * S(sign)
            fb = joint_force[c + sign] * S(sign)
        return fa, fb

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
        made the four checks per node a third of split_step's time there.
        """
        return wp.abs(x) <= S(largest)

    @wp.func
    def check_node(status: wp.array(dtype=wp.int32), un: V, vn: V, dt: S, h: S, step: int, where: int):
        if not (finite(un[0]) and finite(un[1]) and finite(vn[0]) and finite(vn[1])):
            flag_blowup(status, STATUS_NONFINITE, step, where)
        elif wp.dot(vn, vn) * (dt * dt) > S(0.25) * (h * h):  # |v| dt > h/2, without a sqrt
            # a node crossing half its element in one step: the integration is unstable
            flag_blowup(status, STATUS_RUNAWAY, step, where)

    @wp.kernel(enable_backward=False, module="unique")
    def apply_loads(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        load_nodes: wp.array(dtype=wp.vec2i),
        load_kind: wp.array(dtype=wp.int32),
        load_value: wp.array(dtype=V),
        load_prog: wp.array(dtype=wp.int32),
        prog: wp.array(dtype=wp.vec2d),
        clock_time: wp.array(dtype=wp.float64),
        f_ext: wp.array(dtype=V),
    ):
        """Nodal forces, edge tractions and follower pressures at time t_n into f_ext."""
        i = wp.tid()
        nd = load_nodes[i]
        amp = S(amplitude(prog, load_prog[i], clock_time[0]))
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

    @wp.kernel(enable_backward=False, module="unique")
    def split_step(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        f_ext: wp.array(dtype=V),
        f_contact: wp.array(dtype=V),
        has_contact: int,
        joint_force: wp.array(dtype=V),
        tri_edge_joint: wp.array(dtype=wp.int32),
        tri_info: wp.array(dtype=wp.int32),
        mat: wp.array(dtype=MR),
        node_bc: wp.array(dtype=wp.int32),
        node_bc_vel: wp.array(dtype=V),
        node_bc_prog: wp.array(dtype=wp.int32),
        prog: wp.array(dtype=wp.vec2d),
        clock_time: wp.array(dtype=wp.float64),
        clock_step: wp.array(dtype=wp.int32),
        dt: S,
        gravity: V,
        alpha: S,
        track_work: int,
        work: wp.array(dtype=wp.vec4d),
        reaction: wp.array(dtype=V),
        status: wp.array(dtype=wp.int32),
        n_split: int,
    ):
        """One step of a split triangle: CST + its joints' forces + integration of its nodes.

        Launched over n_split rounded up to whole blocks: the lanes past the end redo the
        last triangle and store nothing (every lane must reach the block's work sum).

        Registers: 126 per thread on sm_90 in float32 (40 B spilled), just under the 128
        at which two blocks of 256 threads fit on an SM. Small edits have crossed it (137
        registers: one block per SM, split_step 101 -> 172 us on an H100 at 1e6 triangles);
        launch_bounds=(SPLIT_BLOCK, 2) caps it at 128, for 3 % (H200, same call). bench_core
        reports each kernel's registers on CUDA: check them after editing this kernel.
        """
        lane = wp.tid()
        own = lane < n_split
        t = wp.min(lane, n_split - 1)
        n0 = 3 * t
        n1 = n0 + 1
        n2 = n0 + 2
        X0 = X[n0]
        u0 = u[n0]
        u1 = u[n1]
        u2 = u[n2]
        v0 = v[n0]
        v1 = v[n1]
        v2 = v[n2]
        info = tri_info[t]
        m_id = info >> TRI_MATERIAL_SHIFT
        step = clock_step[0]
        props = mat[m_id]
        fe0, fe1, fe2, fv0, fv1, fv2, A0, h = cst.element_forces(
            X[n1] - X0, X[n2] - X0, u1 - u0, u2 - u0, v1 - v0, v2 - v0,
            props[MAT_LAMBDA], props[MAT_MU], props[MAT_VISCOSITY],
        )
        # forces of the joints on this triangle's edges (edge k runs from node k to k+1)
        fj0, fj1 = edge_joint_force(joint_force, tri_edge_joint[n0])
        fj1b, fj2 = edge_joint_force(joint_force, tri_edge_joint[n1])
        fj2b, fj0b = edge_joint_force(joint_force, tri_edge_joint[n2])
        fj0 += fj0b
        fj1 += fj1b
        fj2 += fj2b
        m = props[MAT_DENSITY] * A0 / S(3.0)
        g = gravity * m
        fx0 = V(S(0.0), S(0.0))
        fx1 = V(S(0.0), S(0.0))
        fx2 = V(S(0.0), S(0.0))
        flags = info & ((1 << TRI_MATERIAL_SHIFT) - 1)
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
            t_half = clock_time[0] + wp.float64(0.5) * wp.float64(dt)
            bc0, vb0 = prescribed_velocity(n0, node_bc, node_bc_vel, node_bc_prog, prog, t_half)
            bc1, vb1 = prescribed_velocity(n1, node_bc, node_bc_vel, node_bc_prog, prog, t_half)
            bc2, vb2 = prescribed_velocity(n2, node_bc, node_bc_vel, node_bc_prog, prog, t_half)
        un0, vn0, r0, d0 = integrate_node(u0, v0, m, fe0 + fv0 + fj0 + fx0 + fc0 + g, bc0, vb0, dt, alpha)
        un1, vn1, r1, d1 = integrate_node(u1, v1, m, fe1 + fv1 + fj1 + fx1 + fc1 + g, bc1, vb1, dt, alpha)
        un2, vn2, r2, d2 = integrate_node(u2, v2, m, fe2 + fv2 + fj2 + fx2 + fc2 + g, bc2, vb2, dt, alpha)
        # The stores come after every input is loaded: the arrays may alias as far as the
        # compiler knows, so a load behind a store waits for it. Clearing f_contact where it
        # was read made split_step 3x slower in a fractured scene (H100, 1e6 triangles: 301
        # vs 103 us). Only the work slot's read-modify-write (one lane per block) follows.
        if own:
            u[n0] = un0
            u[n1] = un1
            u[n2] = un2
            v[n0] = vn0
            v[n1] = vn1
            v[n2] = vn2
            if flags & TRI_HAS_BC:
                reaction[n0] = r0
                reaction[n1] = r1
                reaction[n2] = r2
            if flags & TRI_HAS_LOAD:
                f_ext[n0] = V(S(0.0), S(0.0))
                f_ext[n1] = V(S(0.0), S(0.0))
                f_ext[n2] = V(S(0.0), S(0.0))
            if has_contact != 0:
                f_contact[n0] = V(S(0.0), S(0.0))
                f_contact[n1] = V(S(0.0), S(0.0))
                f_contact[n2] = V(S(0.0), S(0.0))
            check_node(status, un0, vn0, dt, h, step, t)
            check_node(status, un1, vn1, dt, h, step, t)
            check_node(status, un2, vn2, dt, h, step, t)
        if track_work != 0:  # uniform over the launch, so every lane of a block reaches the sum
            w = V4()
            if own:
                # the products of terms that are zero here are skipped (on the CPU the work
                # accounting was about a quarter of split_step)
                ext = flags != 0 or gravity[0] != S(0.0) or gravity[1] != S(0.0)
                visc = props[MAT_VISCOSITY] != S(0.0)
                cont = has_contact != 0
                w = work_increment(fx0 + g, fj0, fv0, fc0, r0, v0, vn0, dt, d0, ext, visc, cont)
                w += work_increment(fx1 + g, fj1, fv1, fc1, r1, v1, vn1, dt, d1, ext, visc, cont)
                w += work_increment(fx2 + g, fj2, fv2, fc2, r2, v2, vn2, dt, d2, ext, visc, cont)
            block_sum = wp.tile_sum(wp.tile(w, preserve_type=True))[0]
            if lane % wp.block_dim() == 0:  # on the CPU (block_dim 1) every lane
                slot = lane // SPLIT_BLOCK
                work[slot] = work[slot] + wp.vec4d(block_sum)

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
        u: wp.array(dtype=V),
        v: wp.array(dtype=V),
        f_ext: wp.array(dtype=V),
        f_contact: wp.array(dtype=V),
        has_contact: int,
        node_bc: wp.array(dtype=wp.int32),
        node_bc_vel: wp.array(dtype=V),
        node_bc_prog: wp.array(dtype=wp.int32),
        prog: wp.array(dtype=wp.vec2d),
        clock_time: wp.array(dtype=wp.float64),
        clock_step: wp.array(dtype=wp.int32),
        dt: S,
        gravity: V,
        alpha: S,
        track_work: int,
        work: wp.array(dtype=wp.vec4d),
        work_offset: int,
        reaction: wp.array(dtype=V),
        status: wp.array(dtype=wp.int32),
    ):
        """Gather the corner forces of a shared node and integrate it."""
        i = wp.tid()
        n = nodes[i]
        fe = V(S(0.0), S(0.0))
        fv = V(S(0.0), S(0.0))
        for k in range(corner_start[i], corner_start[i + 1]):
            fe += corner_elastic[corners[k]]
            fv += corner_viscous[corners[k]]
        m = mass[i]
        g = gravity * m
        fx = f_ext[n]
        fc = V(S(0.0), S(0.0))
        if has_contact != 0:
            fc = f_contact[n]
        bc, vbc = prescribed_velocity(n, node_bc, node_bc_vel, node_bc_prog, prog,
                                      clock_time[0] + wp.float64(0.5) * wp.float64(dt))
        step = clock_step[0]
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
            reaction[n] = r
        if track_work != 0:
            zero = V(S(0.0), S(0.0))
            work[work_offset + i] = work[work_offset + i] + wp.vec4d(
                work_increment(fx + g, zero, fv, fc, r, v0, vn, dt, d, True, True, has_contact != 0))
        check_node(status, un, vn, dt, h, step, -1 - n)

    @wp.kernel(enable_backward=False, module="unique")
    def advance_clock(clock_time: wp.array(dtype=wp.float64), clock_step: wp.array(dtype=wp.int32), dt: S):
        clock_time[0] = clock_time[0] + wp.float64(dt)
        clock_step[0] = clock_step[0] + 1

    # the same source with float atomics made order-fixed on CUDA (Warp's deterministic
    # mode: records sorted and reduced after the kernel); a few loads per node, so cheap
    apply_loads_deterministic = wp.kernel(
        apply_loads.func, name="apply_loads_deterministic", enable_backward=False, module="unique",
        module_options={"deterministic": wp.DeterministicMode.RUN_TO_RUN})

    return types.SimpleNamespace(
        amplitude=amplitude,
        integrate_node=integrate_node,
        apply_loads=apply_loads,
        apply_loads_deterministic=apply_loads_deterministic,
        split_step=split_step,
        corner_forces=corner_forces,
        shared_node_step=shared_node_step,
        advance_clock=advance_clock,
    )
