"""Cohesive crack elements (4-node joints): softening law, forces, stored energy.

Spec section 4. A joint ties the edge (i0, i1) of triangle A to the coincident edge
(i2, i3) of triangle B (i3 ~ i0, i2 ~ i1). Tractions are evaluated at both ends and at
the middle and integrated with Simpson's rule against the linear shape functions.
"""

import types

import warp as wp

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
    ab = EM_A + EM_B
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
    def shear_strength(kn_o: S, c: JC):
        """Mohr-Coulomb shear strength f_s [Pa] from the penalty normal stress k_n o [Pa].

        f_s = c, raised by -k_n o tan(phi_i) where the joint is compressed (k_n o < 0).
        """
        fs = c[JP_COHESION]
        if kn_o < S(0.0):
            fs = fs - kn_o * c[JP_TAN_PHI]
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
        fs = shear_strength(kn * o, c)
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
    def scaled_point_traction(on: S, sn: S, Dprev: S, c: JC, q: S, inv_q: S):
        """point_traction() from on = o h, sn = s h [m^2] and q = h^2, inv_q = 1/h^2.

        A point that was never damaged and is still below both peaks (o <= o_p and
        |s| <= s_p: nearly every point of a specimen before failure) is evaluated without
        h itself. With o = on/h, k_n = p_f/h, o_p = h 2f_t/p_f and s_p = h f_s 2/p_f, the
        tests and the pre-peak law are all in h^2: o <= o_p is on <= h^2 2f_t/p_f,
        |s| <= s_p is |sn| <= h^2 f_s 2/p_f, k_n o = p_f on/h^2, o/o_p = on p_f/(2 f_t h^2)
        and |s|/s_p = |sn|/(h^2 f_s 2/p_f). So the common case needs no square root and no
        division by h (on the CPU they were the longest dependency chain of joint_forces).
        Any other point goes through point_traction with h = sqrt(q).
        """
        kn_o = c[JP_PENALTY] * on * inv_q  # k_n o [Pa]
        fs = shear_strength(kn_o, c)
        op_h = q * c[JP_OP_PER_H]  # o_p h
        sp_h = fs * q * c[JP_SP_PER_FS_H]  # s_p h
        sabs_h = wp.abs(sn)
        if Dprev <= S(0.0) and on <= op_h and sabs_h <= sp_h:
            sigma = kn_o
            if on >= S(0.0):
                sigma = hardening_branch(on * inv_q * c[JP_INV_OP_H]) * c[JP_TENSILE]
            tau = hardening_branch(sabs_h / sp_h) * fs
            if sn < S(0.0):
                tau = -tau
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
            fs = shear_strength(kn * o, c)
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
    def joint_frame(e_ref: V, u0: V, u1: V, u2: V, u3: V):
        """Current edge e = h t [m], its normal h n (into A) and end separations d1, d2 = x_A - x_B [m].

        t, n: the joint's unit tangent and normal, h its current length (not normalised here:
        see scaled_point_traction). e_ref = X1 - X0: the joint's reference edge [m]. Node
        pairs coincide in the reference configuration (X3 = X0, X2 = X1, checked by the
        builder), so separations are differences of displacements alone: no X is read, and
        nothing cancels in float32.
        """
        e = e_ref + S(0.5) * ((u1 + u2) - (u0 + u3))
        return e, V(-e[1], e[0]), u0 - u3, u1 - u2

    @wp.func
    def next_corner(i: int):
        """The node after split node i round its triangle (triangle t owns nodes 3t, 3t + 1, 3t + 2)."""
        if i % 3 == 2:
            return i - 2
        return i + 1

    @wp.func
    def joint_kinematics(joint_edge: wp.array(dtype=V), u: wp.array(dtype=V), ends: wp.vec2i, j: int):
        """joint_frame() of joint j from its ends (i0, i2): i1 and i3 follow them round their triangles."""
        i0 = ends[0]
        i2 = ends[1]
        return joint_frame(joint_edge[j], u[i0], u[next_corner(i0)], u[i2], u[next_corner(i2)])

    @wp.kernel(enable_backward=False, module="unique")
    def joint_forces(
        joint_edge: wp.array(dtype=V),
        u: wp.array(dtype=V),
        joint_ends: wp.array(dtype=wp.vec2i),
        joint_prop: wp.array(dtype=wp.int32),
        props: wp.array(dtype=JC),
        damage: wp.array(dtype=V3),
        joint_state: wp.array(dtype=wp.int32),
        mode_ratio: wp.array(dtype=S),
        joint_force: wp.array(dtype=V),
        broke: wp.array(dtype=wp.int32),
    ):
        """Cohesive forces of every intact joint; breakage.

        joint_ends[j] = (i0, i2): the first node of each side's edge (model.joint_ends: 8 bytes
        per joint instead of the 16 of all four nodes, a joint's largest read).

        joint_force[2j], joint_force[2j + 1]: the forces [N/m] on nodes i0, i1 of side A; side
        B's nodes i3, i2 take their negatives (split_step reads them so), which halves the
        bytes written per joint.
        """
        j = wp.tid()
        if joint_state[j] != JOINT_INTACT:
            return
        e, ne, d1, d2 = joint_kinematics(joint_edge, u, joint_ends[j], j)
        dm = S(0.5) * (d1 + d2)
        c = props[joint_prop[j]]
        Dp = damage[j]
        q = wp.dot(e, e)
        inv_q = S(1.0) / q
        sg1, ta1, D1, a1, b1 = scaled_point_traction(wp.dot(d1, ne), wp.dot(d1, e), Dp[0], c, q, inv_q)
        sgm, tam, Dm, am, bm = scaled_point_traction(wp.dot(dm, ne), wp.dot(dm, e), Dp[1], c, q, inv_q)
        sg2, ta2, D2, a2, b2 = scaled_point_traction(wp.dot(d2, ne), wp.dot(d2, e), Dp[2], c, q, inv_q)
        if D1 != Dp[0] or Dm != Dp[1] or D2 != Dp[2]:  # most joints are undamaged: skip the store
            damage[j] = V3(D1, Dm, D2)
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
        if nbroken >= 2:
            mode = JOINT_MIXED
            if amax >= S(1.0) and amax >= bmax:
                mode = JOINT_MODE_I
            elif bmax >= S(1.0):
                mode = JOINT_MODE_II
            joint_state[j] = mode
            mode_ratio[j] = amax * amax / (amax * amax + bmax * bmax)
            broke[0] = 1  # tells the host (at the next output interval) that free surface appeared
            joint_force[2 * j] = V(S(0.0), S(0.0))
            joint_force[2 * j + 1] = V(S(0.0), S(0.0))
            return
        # Simpson's rule, the middle point's share split between the two end nodes: each
        # takes h/6 of its end's traction sigma n + tau t and h/3 of the middle's; the h
        # cancels against the unnormalised ne = h n, e = h t (-1/6 formed in S: a literal
        # -1.0 / 6.0 would be a float32 constant)
        tr1 = sg1 * ne + ta1 * e
        trm = sgm * ne + tam * e
        tr2 = sg2 * ne + ta2 * e
        joint_force[2 * j] = (tr1 + S(2.0) * trm) * (S(-1.0) / S(6.0))
        joint_force[2 * j + 1] = (tr2 + S(2.0) * trm) * (S(-1.0) / S(6.0))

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

    return types.SimpleNamespace(
        softening=softening,
        length_constants=length_constants,
        point_traction=point_traction,
        scaled_point_traction=scaled_point_traction,
        joint_frame=joint_frame,
        joint_forces=joint_forces,
        joint_energy=joint_energy,
    )
