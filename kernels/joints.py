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
JP_COLUMNS = 7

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
    def strengths(o: S, h: S, ft: S, coh: S, tanphi: S, pf: S):
        """Shear strength f_s [Pa] (Mohr-Coulomb on the penalty normal stress) and limits o_p, s_p [m]."""
        fs = coh
        if o < S(0.0):
            fs = coh - (pf / h) * o * tanphi
        return fs, S(2.0) * h * ft / pf, S(2.0) * h * fs / pf

    @wp.func
    def hardening_branch(x: S):
        """Pre-peak shape 2x - x^2 for 0 <= x <= 1, then 1."""
        xc = wp.min(x, S(1.0))
        return S(2.0) * xc - xc * xc

    @wp.func
    def point_constants(h: S, ft: S, g1: S, g2: S, pf: S, ksoft: S):
        """Per-joint constants shared by its three points (divisions done once per joint).

        Returns (k_n = p_f/h [Pa/m], o_p [m], 1/o_p [1/m], 1/o_t [1/m], 2h/p_f [m/Pa],
        k_soft/G_II [m/J]): o_t = G_I/(k f_t) and s_t = G_II/(k f_s), so with f_s known per
        point, (|s| - s_p)/s_t = (|s| - s_p) f_s k/G_II needs no division.
        """
        kn = pf / h
        op = S(2.0) * ft / kn
        return kn, op, S(1.0) / op, ksoft * ft / g1, S(2.0) / kn, ksoft / g2

    @wp.func
    def point_traction(o: S, s: S, Dprev: S, ft: S, coh: S, tanphi: S,
                       kn: S, op: S, inv_op: S, inv_ot: S, sp_per_fs: S, inv_g2k: S):
        """traction() with the per-joint constants of point_constants()."""
        fs = coh
        if o < S(0.0):
            fs = coh - kn * o * tanphi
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
    def traction(o: S, s: S, h: S, Dprev: S, ft: S, coh: S, tanphi: S, g1: S, g2: S, pf: S, ksoft: S):
        """Normal and shear traction [Pa] at one integration point.

        o: opening [m] (> 0 separates), s: slip [m], h: joint length [m],
        Dprev: largest damage reached so far. Returns (sigma, tau, Dmax, a, b) with a, b
        the Mode I and Mode II damage components of the current state.
        """
        kn, op, inv_op, inv_ot, sp_per_fs, inv_g2k = point_constants(h, ft, g1, g2, pf, ksoft)
        return point_traction(o, s, Dprev, ft, coh, tanphi, kn, op, inv_op, inv_ot, sp_per_fs, inv_g2k)

    @wp.func
    def stored_energy(o: S, s: S, h: S, Dmax: S, ft: S, coh: S, tanphi: S, g1: S, g2: S, pf: S, ksoft: S):
        """Recoverable energy per joint length [J/m^2] at one point (float64).

        Never damaged: the integral of the reversible pre-peak curve; damaged: the
        triangle under the secant (unloading returns along it to the origin).
        Compression is the penalty spring 1/2 (p_f/h) o^2.
        """
        e = wp.float64(0.0)
        if o < S(0.0):
            e = wp.float64(0.5) * wp.float64(pf / h) * wp.float64(o) * wp.float64(o)
        sabs = wp.abs(s)
        if Dmax <= S(0.0):
            fs, op, sp = strengths(o, h, ft, coh, tanphi, pf)
            if o > S(0.0):
                x = wp.float64(o / op)
                e = wp.float64(ft) * wp.float64(op) * (x * x - x * x * x / wp.float64(3.0))
            y = wp.float64(sabs / sp)
            e = e + wp.float64(fs) * wp.float64(sp) * (y * y - y * y * y / wp.float64(3.0))
        else:
            sigma, tau, Dm, a, b = traction(o, s, h, Dmax, ft, coh, tanphi, g1, g2, pf, ksoft)
            if o > S(0.0):
                e = wp.float64(0.5) * wp.float64(sigma) * wp.float64(o)
            e = e + wp.float64(0.5) * wp.float64(tau) * wp.float64(s)
        return e

    @wp.func
    def joint_frame(e_ref: V, u0: V, u1: V, u2: V, u3: V):
        """Length h [m], tangent t, normal n (into A), and end separations d1, d2 = x_A - x_B [m].

        e_ref = X1 - X0: the joint's reference edge [m]. Node pairs coincide in the reference
        configuration (X3 = X0, X2 = X1, checked by the builder), so separations are
        differences of displacements alone: no X is read, and nothing cancels in float32.
        """
        e = e_ref + S(0.5) * ((u1 + u2) - (u0 + u3))
        h = wp.length(e)
        t = e / h
        n = V(-t[1], t[0])
        return h, t, n, u0 - u3, u1 - u2

    @wp.func
    def joint_kinematics(joint_edge: wp.array(dtype=V), u: wp.array(dtype=V), nd: wp.vec4i, j: int):
        return joint_frame(joint_edge[j], u[nd[0]], u[nd[1]], u[nd[2]], u[nd[3]])

    @wp.func
    def joint_constants(props: wp.array2d(dtype=S), p: int):
        """(f_t, c, tan phi_i, G_I, G_II, p_f, softening factor) of property row p."""
        return (props[p, JP_TENSILE], props[p, JP_COHESION], props[p, JP_TAN_PHI], props[p, JP_G1],
                props[p, JP_G2], props[p, JP_PENALTY], props[p, JP_SOFTENING])

    @wp.kernel(enable_backward=False, module="unique")
    def joint_forces(
        joint_edge: wp.array(dtype=V),
        u: wp.array(dtype=V),
        joint_nodes: wp.array(dtype=wp.vec4i),
        joint_prop: wp.array(dtype=wp.int32),
        props: wp.array2d(dtype=S),
        damage: wp.array(dtype=V3),
        joint_state: wp.array(dtype=wp.int32),
        mode_ratio: wp.array(dtype=S),
        joint_force: wp.array(dtype=V),
        broke: wp.array(dtype=wp.int32),
    ):
        """Cohesive forces of every intact joint; breakage.

        joint_force[2j], joint_force[2j + 1]: the forces [N/m] on nodes i0, i1 of side A; side
        B's nodes i3, i2 take their negatives (split_step reads them so), which halves the
        bytes written per joint.
        """
        j = wp.tid()
        if joint_state[j] != JOINT_INTACT:
            return
        h, t, n, d1, d2 = joint_kinematics(joint_edge, u, joint_nodes[j], j)
        dm = S(0.5) * (d1 + d2)
        ft, coh, tanphi, g1, g2, pf, ks = joint_constants(props, joint_prop[j])
        Dp = damage[j]
        kn, op, inv_op, inv_ot, sp_fs, inv_g2k = point_constants(h, ft, g1, g2, pf, ks)
        sg1, ta1, D1, a1, b1 = point_traction(wp.dot(d1, n), wp.dot(d1, t), Dp[0], ft, coh, tanphi,
                                              kn, op, inv_op, inv_ot, sp_fs, inv_g2k)
        sgm, tam, Dm, am, bm = point_traction(wp.dot(dm, n), wp.dot(dm, t), Dp[1], ft, coh, tanphi,
                                              kn, op, inv_op, inv_ot, sp_fs, inv_g2k)
        sg2, ta2, D2, a2, b2 = point_traction(wp.dot(d2, n), wp.dot(d2, t), Dp[2], ft, coh, tanphi,
                                              kn, op, inv_op, inv_ot, sp_fs, inv_g2k)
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
        w_end = h / S(6.0)
        w_mid = h / S(3.0)
        tr1 = sg1 * n + ta1 * t
        trm = sgm * n + tam * t
        tr2 = sg2 * n + ta2 * t
        joint_force[2 * j] = -(w_end * tr1 + w_mid * trm)
        joint_force[2 * j + 1] = -(w_end * tr2 + w_mid * trm)

    @wp.kernel(enable_backward=False, module="unique")
    def joint_energy(
        joint_edge: wp.array(dtype=V),
        u: wp.array(dtype=V),
        joint_nodes: wp.array(dtype=wp.vec4i),
        joint_prop: wp.array(dtype=wp.int32),
        props: wp.array2d(dtype=S),
        damage: wp.array(dtype=V3),
        joint_state: wp.array(dtype=wp.int32),
        energy: wp.array(dtype=wp.float64),
    ):
        """Recoverable energy of each joint [J/m] (0 once broken)."""
        j = wp.tid()
        energy[j] = wp.float64(0.0)
        if joint_state[j] != JOINT_INTACT:
            return
        h, t, n, d1, d2 = joint_kinematics(joint_edge, u, joint_nodes[j], j)
        dm = S(0.5) * (d1 + d2)
        ft, coh, tanphi, g1, g2, pf, ks = joint_constants(props, joint_prop[j])
        D = damage[j]
        e1 = stored_energy(wp.dot(d1, n), wp.dot(d1, t), h, D[0], ft, coh, tanphi, g1, g2, pf, ks)
        em = stored_energy(wp.dot(dm, n), wp.dot(dm, t), h, D[1], ft, coh, tanphi, g1, g2, pf, ks)
        e2 = stored_energy(wp.dot(d2, n), wp.dot(d2, t), h, D[2], ft, coh, tanphi, g1, g2, pf, ks)
        energy[j] = wp.float64(h) * (e1 + wp.float64(4.0) * em + e2) / wp.float64(6.0)

    return types.SimpleNamespace(
        softening=softening,
        traction=traction,
        joint_frame=joint_frame,
        joint_forces=joint_forces,
        joint_energy=joint_energy,
    )
