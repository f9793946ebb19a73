"""Cohesive crack elements (4-node joints): softening law, forces, stored energy.

Spec section 4. A joint ties the edge (i0, i1) of triangle A to the coincident edge
(i2, i3) of triangle B (i3 ~ i0, i2 ~ i1). Tractions are evaluated at both ends and at
the middle and integrated with Simpson's rule against the linear shape functions.
"""

import types

import warp as wp

from .structs import fill

# Columns of the joint-property table (one row per pair of materials).
JP_TENSILE = 0  # f_t [Pa]
JP_COHESION = 1  # c [Pa]
JP_TAN_PHI = 2  # tan(phi_i) [-]
JP_G1 = 3  # G_I [J/m^2]
JP_G2 = 4  # G_II [J/m^2]
JP_PENALTY = 5  # p_f [Pa]
JP_SOFTENING = 6  # k in o_t = G/(k f_t): 0.386307 (energy-exact) or 1/3 (Y-Geo)
# Derived columns (filled by the builder in float64): the law's constants that do not depend
# on the joint's current length h, so the kernel divides once per joint (1/h), not six times.
JP_OP_PER_H = 7  # 2 f_t/p_f: o_p = h * this [-]
JP_INV_OP_H = 8  # p_f/(2 f_t): 1/o_p = this / h [-]
JP_INV_OT = 9  # k f_t/G_I = 1/o_t [1/m]
JP_SP_PER_FS_H = 10  # 2/p_f: s_p = h f_s * this [1/Pa]
JP_INV_G2K = 11  # k/G_II: 1/s_t = f_s * this [m/J]
JP_COLUMNS = 12


def joint_row(scalar):
    """One row of the joint-property table (a 1-D array of these: see cst.material_row)."""
    return wp.types.vector(JP_COLUMNS, scalar)


def derived_joint_columns(row):
    """Fill the derived columns of one property row (a float64 array of JP_COLUMNS) in place."""
    ft, pf, k = row[JP_TENSILE], row[JP_PENALTY], row[JP_SOFTENING]
    row[JP_OP_PER_H] = 2.0 * ft / pf
    row[JP_INV_OP_H] = pf / (2.0 * ft)
    row[JP_INV_OT] = k * ft / row[JP_G1]
    row[JP_SP_PER_FS_H] = 2.0 / pf
    row[JP_INV_G2K] = k / row[JP_G2]
    return row

#: joints per thread of joint_forces_chunked (the CPU form); 128 vectorized better than 64 (2-core Xeon)
JOINT_CHUNK = 128

# Joint states (int32): intact, or broken by mode.
JOINT_INTACT = 0
JOINT_MODE_I = 1
JOINT_MODE_II = 2
JOINT_MIXED = 3

# Evans-Marathe softening constants (Munjiza 2004).
EM_A = 0.63
EM_B = 1.8
EM_C = 6.0


def make_joints(scalar):
    """Joint helpers and kernels for one float type."""
    S = scalar
    V = wp.types.vector(2, S)
    V3 = wp.types.vector(3, S)
    JC = joint_row(S)
    ChunkS = wp.types.vector(JOINT_CHUNK, S)  # per-joint values of one chunk, in local memory
    ChunkI = wp.types.vector(JOINT_CHUNK, wp.int32)
    ab = EM_A + EM_B

    @wp.struct
    class JointStep:
        """What the joint law reads and writes each step: the Model's joints (reference edge
        joint_edge [m], edge ends (i0, i2), property row and table) and the State's nodal
        displacements u [m], damage, joint_state, mode_ratio, joint_force [N/m] and the
        breakage flag broke."""
        joint_edge: wp.array(dtype=V)
        u: wp.array(dtype=V)
        joint_ends: wp.array(dtype=wp.vec2i)
        joint_prop: wp.array(dtype=wp.int32)
        props: wp.array(dtype=JC)
        damage: wp.array(dtype=V3)
        joint_state: wp.array(dtype=wp.int32)
        mode_ratio: wp.array(dtype=S)
        joint_force: wp.array(dtype=V)
        broke: wp.array(dtype=wp.int32)

    @wp.struct
    class JointViews:
        """One-component views (the same memory) of joint_edge, u, joint_ends, the property
        table and damage, and the joint count: what joint_forces_chunked's SIMD loop reads."""
        joint_edge_s: wp.array(dtype=S)
        u_s: wp.array(dtype=S)
        joint_ends_s: wp.array(dtype=wp.int32)
        props_s: wp.array(dtype=S)
        damage_s: wp.array(dtype=S)
        n_joints: int
    exp_coef = (EM_A + EM_C * EM_B) / (ab * (1.0 - ab))
    pre = (ab - 1.0) / ab

    @wp.func
    def softening(D: S):
        """z(D): 1 at D = 0, 0 at D = 1, area 0.386307 in between."""
        d = wp.clamp(D, S(0.0), S(1.0))
        one_minus = S(1.0) - d
        om2 = one_minus * one_minus
        return (S(1.0) - S(pre) * wp.exp(d * S(exp_coef))) * (
            S(EM_A) * one_minus + S(EM_B) * om2 * om2 * om2  # (1 - D)^c with c = 6
        )

    @wp.func
    def hardening_branch(x: S):
        """Pre-peak shape 2x - x^2 for 0 <= x <= 1, then 1."""
        xc = wp.min(x, S(1.0))
        return S(2.0) * xc - xc * xc

    @wp.func
    def shear_strength(kn_o: S, cohesion: S, tan_phi: S):
        """Mohr-Coulomb shear strength f_s [Pa] from the penalty normal stress k_n o [Pa].

        f_s = c, raised by -k_n o tan(phi_i) where the joint is compressed (k_n o < 0).
        """
        fs = cohesion
        if kn_o < S(0.0):
            fs = fs - kn_o * tan_phi
        return fs

    @wp.func
    def length_constants(h: S, inv_h: S, c: JC):
        """The law's constants that scale with the joint length h [m] (1/h given: no division).

        Returns (k_n = p_f/h [Pa/m], o_p = 2 h f_t/p_f [m], 1/o_p [1/m], s_p/f_s = 2h/p_f [m/Pa]).
        """
        return c[JP_PENALTY] * inv_h, h * c[JP_OP_PER_H], inv_h * c[JP_INV_OP_H], h * c[JP_SP_PER_FS_H]

    @wp.func
    def point_traction(o: S, s: S, Dprev: S, c: JC, kn: S, op: S, inv_op: S, sp_per_fs: S):
        """Normal and shear traction [Pa] at one integration point.

        o: opening [m] (> 0 separates), s: slip [m], Dprev: largest damage reached so far;
        c: the property row, (kn, op, inv_op, sp_per_fs) its length_constants. With
        o_t = G_I/(k f_t) and s_t = G_II/(k f_s), (o - o_p)/o_t = (o - o_p) JP_INV_OT and
        (|s| - s_p)/s_t = (|s| - s_p) f_s JP_INV_G2K. Returns (sigma, tau, Dmax, a, b) with
        a, b the Mode I and Mode II damage components of the current state.
        """
        ft = c[JP_TENSILE]
        inv_ot = c[JP_INV_OT]
        inv_g2k = c[JP_INV_G2K]
        fs = shear_strength(kn * o, c[JP_COHESION], c[JP_TAN_PHI])
        sp = fs * sp_per_fs
        sabs = wp.abs(s)
        a = wp.max((o - op) * inv_ot, S(0.0))
        b = wp.max((sabs - sp) * fs * inv_g2k, S(0.0))
        Dcur = S(0.0)
        if a > S(0.0) or b > S(0.0):
            Dcur = wp.min(wp.sqrt(a * a + b * b), S(1.0))
        Dmax = wp.max(Dprev, Dcur)
        z = S(1.0)
        if Dmax > S(0.0):  # intact points (the vast majority) skip the exponential
            z = softening(Dmax)
        sigma = S(0.0)
        tau = S(0.0)
        if o < S(0.0):
            sigma = kn * o
        if Dmax <= S(0.0) or Dcur >= Dmax:
            # on the loading envelope (or never damaged: elastic and reversible)
            if o >= S(0.0):
                sigma = hardening_branch(o * inv_op) * z * ft
            tau = hardening_branch(sabs / sp) * z * fs
        else:
            # below the envelope: secant to the envelope point at Dmax, per component
            if o >= S(0.0):
                sigma = z * ft * wp.min(o / (op + Dmax / inv_ot), S(1.0))
            tau = z * fs * wp.min(sabs / (sp + Dmax / (fs * inv_g2k)), S(1.0))
        if s < S(0.0):
            tau = -tau
        return sigma, tau, Dmax, a, b

    @wp.func
    def prepeak_traction(on: S, sn: S, q: S, inv_q: S, ft: S, cohesion: S, tan_phi: S, pf: S,
                         op_per_h: S, inv_op_h: S, sp_per_fs_h: S):
        """The never-damaged law from on = o h, sn = s h [m^2], q = h^2, inv_q = 1/h^2.

        Returns (sigma, tau [Pa], below): below = the point is below both peaks (o <= o_p
        and |s| <= s_p), where (sigma, tau) is its traction if it was never damaged. The
        property columns come as scalars (JP_TENSILE, JP_COHESION, JP_TAN_PHI, JP_PENALTY,
        JP_OP_PER_H, JP_INV_OP_H, JP_SP_PER_FS_H), so that the CPU's chunked joint kernel
        can evaluate it in vector registers (see joint_forces_chunked).

        With o = on/h, k_n = p_f/h, o_p = h 2f_t/p_f and s_p = h f_s 2/p_f, the tests and
        the pre-peak law are all in h^2: o <= o_p is on <= h^2 2f_t/p_f, |s| <= s_p is
        |sn| <= h^2 f_s 2/p_f, k_n o = p_f on/h^2, o/o_p = on p_f/(2 f_t h^2) and
        |s|/s_p = |sn|/(h^2 f_s 2/p_f): no square root and no division by h (on the CPU
        they were the longest dependency chain of joint_forces).
        """
        kn_o = pf * on * inv_q  # k_n o [Pa]
        fs = shear_strength(kn_o, cohesion, tan_phi)
        op_h = q * op_per_h  # o_p h
        sp_h = fs * q * sp_per_fs_h  # s_p h
        sabs_h = wp.abs(sn)
        sigma = kn_o
        if on >= S(0.0):
            sigma = hardening_branch(on * inv_q * inv_op_h) * ft
        tau = hardening_branch(sabs_h / sp_h) * fs
        if sn < S(0.0):
            tau = -tau
        return sigma, tau, on <= op_h and sabs_h <= sp_h

    @wp.func
    def scaled_point_traction(on: S, sn: S, Dprev: S, c: JC, q: S, inv_q: S):
        """point_traction() from on = o h, sn = s h [m^2] and q = h^2, inv_q = 1/h^2.

        A point that was never damaged and is still below both peaks (nearly every point
        of a specimen before failure) takes prepeak_traction, without h itself; any other
        point goes through point_traction with h = sqrt(q).
        """
        sigma, tau, below = prepeak_traction(
            on, sn, q, inv_q, c[JP_TENSILE], c[JP_COHESION], c[JP_TAN_PHI], c[JP_PENALTY],
            c[JP_OP_PER_H], c[JP_INV_OP_H], c[JP_SP_PER_FS_H])
        if Dprev <= S(0.0) and below:
            return sigma, tau, S(0.0), S(0.0), S(0.0)
        h = wp.sqrt(q)
        inv_h = S(1.0) / h
        kn, op, inv_op, sp_per_fs = length_constants(h, inv_h, c)
        return point_traction(on * inv_h, sn * inv_h, Dprev, c, kn, op, inv_op, sp_per_fs)

    @wp.func
    def stored_energy(o: S, s: S, h: S, Dmax: S, c: JC):
        """Recoverable energy per joint length [J/m^2] at one point (float64).

        Never damaged: the integral of the reversible pre-peak curve; damaged: the
        triangle under the secant (unloading returns along it to the origin).
        Compression is the penalty spring 1/2 (p_f/h) o^2.
        """
        kn, op, inv_op, sp_per_fs = length_constants(h, S(1.0) / h, c)
        e = wp.float64(0.0)
        if o < S(0.0):
            e = wp.float64(0.5) * wp.float64(kn) * wp.float64(o) * wp.float64(o)
        sabs = wp.abs(s)
        if Dmax <= S(0.0):
            ft = c[JP_TENSILE]
            fs = shear_strength(kn * o, c[JP_COHESION], c[JP_TAN_PHI])
            sp = fs * sp_per_fs
            if o > S(0.0):
                x = wp.float64(o * inv_op)
                e = wp.float64(ft) * wp.float64(op) * (x * x - x * x * x / wp.float64(3.0))
            y = wp.float64(sabs / sp)
            e = e + wp.float64(fs) * wp.float64(sp) * (y * y - y * y * y / wp.float64(3.0))
        else:
            sigma, tau, Dm, a, b = point_traction(o, s, Dmax, c, kn, op, inv_op, sp_per_fs)
            if o > S(0.0):
                e = wp.float64(0.5) * wp.float64(sigma) * wp.float64(o)
            e = e + wp.float64(0.5) * wp.float64(tau) * wp.float64(s)
        return e

    @wp.func
    def frame_components(erx: S, ery: S, u0x: S, u0y: S, u1x: S, u1y: S, u2x: S, u2y: S, u3x: S, u3y: S):
        """joint_frame() in components: (e_x, e_y, d1_x, d1_y, d2_x, d2_y) [m]; h n = (-e_y, e_x)."""
        ex = erx + S(0.5) * ((u1x + u2x) - (u0x + u3x))
        ey = ery + S(0.5) * ((u1y + u2y) - (u0y + u3y))
        return ex, ey, u0x - u3x, u0y - u3y, u1x - u2x, u1y - u2y

    @wp.func
    def joint_frame(e_ref: V, u0: V, u1: V, u2: V, u3: V):
        """Current edge e = h t [m], its normal h n (into A) and end separations d1, d2 = x_A - x_B [m].

        t, n: the joint's unit tangent and normal, h its current length (not normalised here:
        see scaled_point_traction). e_ref = X1 - X0: the joint's reference edge [m]. Node
        pairs coincide in the reference configuration (X3 = X0, X2 = X1, checked by the
        builder), so separations are differences of displacements alone: no X is read, and
        nothing cancels in float32.
        """
        ex, ey, d1x, d1y, d2x, d2y = frame_components(
            e_ref[0], e_ref[1], u0[0], u0[1], u1[0], u1[1], u2[0], u2[1], u3[0], u3[1])
        return V(ex, ey), V(-ey, ex), V(d1x, d1y), V(d2x, d2y)

    @wp.func
    def point_measures(dx: S, dy: S, ex: S, ey: S):
        """(o h, s h) [m^2] of a point with separation d [m] on the edge e = h t [m]: d . h n, d . h t."""
        return dx * (-ey) + dy * ex, dx * ex + dy * ey

    @wp.func
    def end_force(sg_end: S, ta_end: S, sg_mid: S, ta_mid: S, ex: S, ey: S):
        """Cohesive force [N/m] on a side-A end node from the tractions [Pa] at its end and the middle.

        Simpson's rule, the middle point's share split between the two end nodes: each node
        takes h/6 of its end's traction sigma n + tau t and h/3 of the middle's; the h
        cancels against the unnormalised h n = (-e_y, e_x), e = h t (-1/6 formed in S: a
        literal -1.0 / 6.0 would be a float32 constant).
        """
        sixth = S(-1.0) / S(6.0)
        fx = ((sg_end * (-ey) + ta_end * ex) + S(2.0) * (sg_mid * (-ey) + ta_mid * ex)) * sixth
        fy = ((sg_end * ex + ta_end * ey) + S(2.0) * (sg_mid * ex + ta_mid * ey)) * sixth
        return fx, fy

    @wp.func
    def next_corner(i: int):
        """The node after split node i round its triangle (triangle t owns nodes 3t, 3t + 1, 3t + 2)."""
        if i % 3 == 2:
            return i - 2
        return i + 1

    @wp.func
    def joint_measures(erx: S, ery: S, u0x: S, u0y: S, u1x: S, u1y: S, u2x: S, u2y: S, u3x: S, u3y: S):
        """What the law needs of a joint, from its reference edge and its nodes' displacements [m].

        Returns (e_x, e_y [m], q = h^2 [m^2], 1/h^2, then o h, s h [m^2] at end 1, the middle
        and end 2): the frame_components, with the middle separation (d1 + d2)/2.
        """
        ex, ey, d1x, d1y, d2x, d2y = frame_components(erx, ery, u0x, u0y, u1x, u1y, u2x, u2y, u3x, u3y)
        q = ex * ex + ey * ey
        on1, sn1 = point_measures(d1x, d1y, ex, ey)
        onm, snm = point_measures(S(0.5) * (d1x + d2x), S(0.5) * (d1y + d2y), ex, ey)
        on2, sn2 = point_measures(d2x, d2y, ex, ey)
        return ex, ey, q, S(1.0) / q, on1, sn1, onm, snm, on2, sn2

    @wp.func
    def joint_u(u: wp.array(dtype=V), ends: wp.vec2i):
        """The displacements of a joint's nodes i0, i1, i2, i3 [m], from its ends (i0, i2): i1 and
        i3 follow them round their triangles."""
        i0 = ends[0]
        i2 = ends[1]
        return u[i0], u[next_corner(i0)], u[i2], u[next_corner(i2)]

    @wp.func
    def joint_nodes(joint_edge: wp.array(dtype=V), u: wp.array(dtype=V), ends: wp.vec2i, j: int):
        """Reference edge of joint j and the displacements of its nodes (joint_u)."""
        u0, u1, u2, u3 = joint_u(u, ends)
        return joint_edge[j], u0, u1, u2, u3

    @wp.func
    def joint_kinematics(joint_edge: wp.array(dtype=V), u: wp.array(dtype=V), ends: wp.vec2i, j: int):
        """joint_frame() of joint j."""
        e_ref, u0, u1, u2, u3 = joint_nodes(joint_edge, u, ends, j)
        return joint_frame(e_ref, u0, u1, u2, u3)

    @wp.func
    def joint_law(j: int, a: JointStep, u0: V, u1: V, u2: V, u3: V, Dp: V3):
        """The law of intact joint j from its nodes' displacements u0..u3 [m] and its damage Dp.

        Returns (f1x, f1y, f2x, f2y: the forces [N/m] on nodes i0, i1 of side A, zero if the
        joint breaks; D1, Dm, D2: its new damage; nbroken, amax, bmax: what break_joint
        records). A pure function of its inputs: joint_forces and the fused step
        (kernels/fused.py), which evaluates it on both sides of a joint, get the same bits.
        """
        e_ref = a.joint_edge[j]
        ex, ey, q, inv_q, on1, sn1, onm, snm, on2, sn2 = joint_measures(
            e_ref[0], e_ref[1], u0[0], u0[1], u1[0], u1[1], u2[0], u2[1], u3[0], u3[1])
        c = a.props[a.joint_prop[j]]
        sg1, ta1, D1, a1, b1 = scaled_point_traction(on1, sn1, Dp[0], c, q, inv_q)
        sgm, tam, Dm, am, bm = scaled_point_traction(onm, snm, Dp[1], c, q, inv_q)
        sg2, ta2, D2, a2, b2 = scaled_point_traction(on2, sn2, Dp[2], c, q, inv_q)
        nbroken = int(0)
        amax = S(0.0)
        bmax = S(0.0)
        if D1 >= S(1.0):
            nbroken += 1
            amax = wp.max(amax, a1)
            bmax = wp.max(bmax, b1)
        if Dm >= S(1.0):
            nbroken += 1
            amax = wp.max(amax, am)
            bmax = wp.max(bmax, bm)
        if D2 >= S(1.0):
            nbroken += 1
            amax = wp.max(amax, a2)
            bmax = wp.max(bmax, b2)
        f1x, f1y = end_force(sg1, ta1, sgm, tam, ex, ey)
        f2x, f2y = end_force(sg2, ta2, sgm, tam, ex, ey)
        if nbroken >= 2:
            f1x = S(0.0)
            f1y = S(0.0)
            f2x = S(0.0)
            f2y = S(0.0)
        return f1x, f1y, f2x, f2y, D1, Dm, D2, nbroken, amax, bmax

    @wp.func
    def break_joint(j: int, a: JointStep, nbroken: int, amax: S, bmax: S):
        """Record joint j as broken (its mode from the Mode I / II components amax, bmax) if
        two of its three points are (nbroken >= 2)."""
        if nbroken < 2:
            return
        mode = JOINT_MIXED
        if amax >= S(1.0) and amax >= bmax:
            mode = JOINT_MODE_I
        elif bmax >= S(1.0):
            mode = JOINT_MODE_II
        a.joint_state[j] = mode
        a.mode_ratio[j] = amax * amax / (amax * amax + bmax * bmax)
        a.broke[0] = 1  # tells the host (at the next output interval) that free surface appeared

    @wp.func
    def update_joint(j: int, a: JointStep):
        """Cohesive forces, damage and breakage of intact joint j (see joint_forces)."""
        damage = a.damage
        joint_force = a.joint_force
        u0, u1, u2, u3 = joint_u(a.u, a.joint_ends[j])
        Dp = damage[j]
        f1x, f1y, f2x, f2y, D1, Dm, D2, nbroken, amax, bmax = joint_law(j, a, u0, u1, u2, u3, Dp)
        if D1 != Dp[0] or Dm != Dp[1] or D2 != Dp[2]:  # most joints are undamaged: skip the store
            damage[j] = V3(D1, Dm, D2)
        break_joint(j, a, nbroken, amax, bmax)
        joint_force[2 * j] = V(f1x, f1y)  # zero where it broke
        joint_force[2 * j + 1] = V(f2x, f2y)

    @wp.kernel(enable_backward=False, module="unique")
    def joint_forces(a: JointStep):
        """Cohesive forces of every intact joint; breakage (one thread per joint: the CUDA form).

        joint_ends[j] = (i0, i2): the first node of each side's edge (model.joint_ends: 8 bytes
        per joint instead of the 16 of all four nodes, a joint's largest read).

        joint_force[2j], joint_force[2j + 1]: the forces [N/m] on nodes i0, i1 of side A; side
        B's nodes i3, i2 take their negatives (split_step reads them so), which halves the
        bytes written per joint.
        """
        j = wp.tid()
        if a.joint_state[j] != JOINT_INTACT:
            return
        update_joint(j, a)

    @wp.kernel(enable_backward=False, module="unique")
    def joint_forces_chunked(a: JointStep, views: JointViews):
        """joint_forces for the CPU: one thread per JOINT_CHUNK joints, the common case in SIMD.

        The same results as joint_forces, bit for bit (tests/test_joints.py). Warp's CPU
        backend runs threads one after another and LLVM does not vectorize across them,
        but it does vectorize a loop inside a thread when the loop stores only to local
        memory and holds no vector or matrix value (loads of wp.vec2 and its operators
        are struct-typed, which stops the vectorizer). So the first loop reads scalar views
        (`*_s`: the same memory as the vector arrays, one component per element) and puts
        each joint's forces in local vectors, with the flag "intact, never damaged and
        below both peaks at its three points" (prepeak_traction). The second loop, scalar,
        stores those forces and sends every other intact joint through update_joint.
        """
        base = wp.tid() * JOINT_CHUNK
        joint_prop = a.joint_prop
        joint_state = a.joint_state
        joint_force = a.joint_force
        joint_edge_s = views.joint_edge_s
        u_s = views.u_s
        joint_ends_s = views.joint_ends_s
        props_s = views.props_s
        damage_s = views.damage_s
        n_joints = views.n_joints
        n_intact = int(0)  # a chunk of broken joints (a fragmented region) is skipped
        for k in range(JOINT_CHUNK):
            n_intact += wp.where(joint_state[wp.min(base + k, n_joints - 1)] == JOINT_INTACT, 1, 0)
        if n_intact == 0:
            return
        fx1 = ChunkS()
        fy1 = ChunkS()
        fx2 = ChunkS()
        fy2 = ChunkS()
        simple = ChunkI()
        for k in range(JOINT_CHUNK):
            j = wp.min(base + k, n_joints - 1)  # the last chunk's tail repeats the last joint
            i0 = joint_ends_s[2 * j]
            i2 = joint_ends_s[2 * j + 1]
            i1 = next_corner(i0)
            i3 = next_corner(i2)
            ex, ey, q, inv_q, on1, sn1, onm, snm, on2, sn2 = joint_measures(
                joint_edge_s[2 * j], joint_edge_s[2 * j + 1], u_s[2 * i0], u_s[2 * i0 + 1],
                u_s[2 * i1], u_s[2 * i1 + 1], u_s[2 * i2], u_s[2 * i2 + 1], u_s[2 * i3], u_s[2 * i3 + 1])
            r = JP_COLUMNS * joint_prop[j]
            ft = props_s[r + JP_TENSILE]
            coh = props_s[r + JP_COHESION]
            tphi = props_s[r + JP_TAN_PHI]
            pf = props_s[r + JP_PENALTY]
            oph = props_s[r + JP_OP_PER_H]
            iop = props_s[r + JP_INV_OP_H]
            sph = props_s[r + JP_SP_PER_FS_H]
            sg1, ta1, below1 = prepeak_traction(on1, sn1, q, inv_q, ft, coh, tphi, pf, oph, iop, sph)
            sgm, tam, belowm = prepeak_traction(onm, snm, q, inv_q, ft, coh, tphi, pf, oph, iop, sph)
            sg2, ta2, below2 = prepeak_traction(on2, sn2, q, inv_q, ft, coh, tphi, pf, oph, iop, sph)
            undamaged = damage_s[3 * j] <= S(0.0) and damage_s[3 * j + 1] <= S(0.0) and damage_s[3 * j + 2] <= S(0.0)
            f1x, f1y = end_force(sg1, ta1, sgm, tam, ex, ey)
            f2x, f2y = end_force(sg2, ta2, sgm, tam, ex, ey)
            fx1[k] = f1x
            fy1[k] = f1y
            fx2[k] = f2x
            fy2[k] = f2y
            simple[k] = wp.where(undamaged and below1 and belowm and below2, 1, 0)
        for k in range(JOINT_CHUNK):
            j = base + k
            if j < n_joints:
                if joint_state[j] == JOINT_INTACT:
                    if simple[k] != 0:
                        joint_force[2 * j] = V(fx1[k], fy1[k])
                        joint_force[2 * j + 1] = V(fx2[k], fy2[k])
                    else:
                        update_joint(j, a)

    @wp.kernel(enable_backward=False, module="unique")
    def joint_energy(
        joint_edge: wp.array(dtype=V),
        u: wp.array(dtype=V),
        joint_ends: wp.array(dtype=wp.vec2i),
        joint_prop: wp.array(dtype=wp.int32),
        props: wp.array(dtype=JC),
        damage: wp.array(dtype=V3),
        joint_state: wp.array(dtype=wp.int32),
        energy: wp.array(dtype=wp.float64),
    ):
        """Recoverable energy of each joint [J/m] (0 once broken)."""
        j = wp.tid()
        energy[j] = wp.float64(0.0)
        if joint_state[j] != JOINT_INTACT:
            return
        edge, n_edge, d1, d2 = joint_kinematics(joint_edge, u, joint_ends[j], j)
        h = wp.length(edge)
        t = edge / h
        n = n_edge / h
        dm = S(0.5) * (d1 + d2)
        c = props[joint_prop[j]]
        D = damage[j]
        e1 = stored_energy(wp.dot(d1, n), wp.dot(d1, t), h, D[0], c)
        em = stored_energy(wp.dot(dm, n), wp.dot(dm, t), h, D[1], c)
        e2 = stored_energy(wp.dot(d2, n), wp.dot(d2, t), h, D[2], c)
        energy[j] = wp.float64(h) * (e1 + wp.float64(4.0) * em + e2) / wp.float64(6.0)

    # --- launch wrappers (the Solver's joint step) -----------------------------------------
    def joint_step(model, state):
        """The JointStep of a Model and one of its States (make it once per State: a captured
        launch keeps the arrays it held)."""
        return fill(JointStep, joint_edge=model.joint_edge, u=state.u, joint_ends=model.joint_ends,
                    joint_prop=model.joint_prop, props=model.joint_props, damage=state.damage,
                    joint_state=state.joint_state, mode_ratio=state.mode_ratio, joint_force=state.joint_force,
                    broke=state.joint_broke)

    def joint_views(views: dict, n_joints: int):
        """The JointViews of the one-component views `views` (by name: joint_edge, u,
        joint_ends, joint_props, damage)."""
        return fill(JointViews, joint_edge_s=views["joint_edge"], u_s=views["u"], joint_ends_s=views["joint_ends"],
                    props_s=views["joint_props"], damage_s=views["damage"], n_joints=n_joints)

    def launch_joint_forces(a, n_joints: int, device, views=None):
        """joint_forces over n_joints joints (one thread each), or with views (a JointViews; the
        CPU) joint_forces_chunked: the same results."""
        if views is not None:
            wp.launch(joint_forces_chunked, -(-n_joints // JOINT_CHUNK), device=device, inputs=[a, views])
        else:
            wp.launch(joint_forces, n_joints, device=device, inputs=[a])

    return types.SimpleNamespace(
        JointStep=JointStep,
        JointViews=JointViews,
        joint_step=joint_step,
        joint_views=joint_views,
        launch_joint_forces=launch_joint_forces,
        joint_law=joint_law,
        joint_u=joint_u,
        break_joint=break_joint,
        softening=softening,
        length_constants=length_constants,
        point_traction=point_traction,
        scaled_point_traction=scaled_point_traction,
        prepeak_traction=prepeak_traction,
        joint_frame=joint_frame,
        joint_forces=joint_forces,
        joint_forces_chunked=joint_forces_chunked,
        joint_energy=joint_energy,
    )
