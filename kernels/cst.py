"""Constant-strain triangle (CST): kinematics, Cauchy stress, nodal forces, energy density.

Spec section 3. The law T = mu/J (B - I) + lambda/2 (J - 1/J) I is the compressible
neo-Hookean solid with stored energy per reference area
    W(F) = mu/2 (tr(F^T F) - 2 - 2 ln J) + lambda/4 (J^2 - 1 - 2 ln J),
so it is hyperelastic (energy is a state function) and rotation-objective.
Everything is written in the displacement gradient H = F - I: with strains ~1e-4 the
products of F would lose four digits in float32, H keeps them.
"""

import types

import warp as wp

# Columns of the per-material table used by element kernels.
MAT_DENSITY = 0
MAT_LAMBDA = 1
MAT_MU = 2
MAT_VISCOSITY = 3  # 2 beta sqrt(E rho) [Pa s/m]; times the element size gives eta
MAT_COLUMNS = 4


def material_row(scalar):
    """One row of the material table: the device table is a 1-D array of these.

    Property tables are 1-D arrays of row vectors, not 2-D arrays: Warp's CPU backend
    compiles a kernel whose arrays are all 1-D with constant strides and a plain task
    index (no integer division per thread), and one row is one load.
    """
    return wp.types.vector(MAT_COLUMNS, scalar)


def make_cst(scalar):
    """CST helpers for one float type (wp.float32 or wp.float64)."""
    S = scalar
    V = wp.types.vector(2, S)
    M = wp.types.matrix((2, 2), S)

    @wp.func
    def perp_out(e: V):
        """Outward normal (length = |e|) of an edge e traversed counter-clockwise."""
        return V(e[1], -e[0])

    @wp.func
    def reference_inverse(dX1: V, dX2: V):
        """Dm^-1 and 2*A0 for reference edges dX1 = X1 - X0, dX2 = X2 - X0."""
        det = dX1[0] * dX2[1] - dX1[1] * dX2[0]
        inv = S(1.0) / det
        return M(dX2[1] * inv, -dX2[0] * inv, -dX1[1] * inv, dX1[0] * inv), det

    @wp.func
    def min_altitude(dX1: V, dX2: V, det: S):
        """Smallest altitude 2 A0 / longest edge [m]."""
        l2 = wp.max(wp.max(wp.dot(dX1, dX1), wp.dot(dX2, dX2)), wp.length_sq(dX2 - dX1))
        return det / wp.sqrt(l2)

    @wp.func
    def cauchy_stress(H: M, lam: S, mu: S):
        """Elastic Cauchy stress [Pa] and J for the displacement gradient H = F - I."""
        trH = H[0, 0] + H[1, 1]
        detH = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
        jm1 = trH + detH  # J - 1, without cancellation
        J = S(1.0) + jm1
        # B - I = H + H^T + H H^T
        bm = H + wp.transpose(H) + H * wp.transpose(H)
        vol = S(0.5) * lam * jm1 * (J + S(1.0)) / J  # lambda/2 (J - 1/J)
        T = bm * (mu / J)
        T = T + M(vol, S(0.0), S(0.0), vol)
        return T, J

    @wp.func
    def rate_of_deformation(dv1: V, dv2: V, Dm_inv: M, H: M, J: S):
        """D = sym(L), L = Dv Dm^-1 F^-1 [1/s]."""
        Fi = M(S(1.0) + H[1, 1], -H[0, 1], -H[1, 0], S(1.0) + H[0, 0]) * (S(1.0) / J)
        L = M(dv1[0], dv2[0], dv1[1], dv2[1]) * Dm_inv * Fi
        return S(0.5) * (L + wp.transpose(L))

    @wp.func
    def element_forces(dX1: V, dX2: V, du1: V, du2: V, dv1: V, dv2: V, lam: S, mu: S, visc: S):
        """Elastic and viscous nodal forces [N/m] of one triangle, and its geometry.

        Inputs are edge differences from node 0: reference dX, displacement du,
        velocity dv. Returns (fe0, fe1, fe2, fv0, fv1, fv2, A0, h_min).
        """
        Dm_inv, det = reference_inverse(dX1, dX2)
        H = M(du1[0], du2[0], du1[1], du2[1]) * Dm_inv
        T, J = cauchy_stress(H, lam, mu)
        h = min_altitude(dX1, dX2, det)
        e01 = dX1 + du1
        e02 = dX2 + du2
        n0 = perp_out(e02 - e01)  # edge 1 -> 2, opposite node 0
        n1 = perp_out(-e02)  # edge 2 -> 0
        n2 = perp_out(e01)  # edge 0 -> 1
        half = S(0.5)
        fe0 = T * n0 * half
        fe1 = T * n1 * half
        fe2 = T * n2 * half
        fv0 = V(S(0.0), S(0.0))
        fv1 = V(S(0.0), S(0.0))
        fv2 = V(S(0.0), S(0.0))
        if visc > S(0.0):
            Tv = rate_of_deformation(dv1, dv2, Dm_inv, H, J) * (visc * h)
            fv0 = Tv * n0 * half
            fv1 = Tv * n1 * half
            fv2 = Tv * n2 * half
        return fe0, fe1, fe2, fv0, fv1, fv2, half * det, h

    @wp.func
    def energy_density(H: M, lam: S, mu: S):
        """Stored energy per reference area W(F) [J/m^2 per unit thickness = Pa], in float64."""
        h00 = wp.float64(H[0, 0])
        h01 = wp.float64(H[0, 1])
        h10 = wp.float64(H[1, 0])
        h11 = wp.float64(H[1, 1])
        jm1 = h00 + h11 + h00 * h11 - h01 * h10
        # ln J without cancellation for small strain: log1p via a Taylor series near 0
        lnJ = wp.log(wp.float64(1.0) + jm1)
        if wp.abs(jm1) < wp.float64(1.0e-3):
            lnJ = jm1 * (wp.float64(1.0) - jm1 * (wp.float64(0.5) - jm1 * (wp.float64(1.0) / wp.float64(3.0) - jm1 * wp.float64(0.25))))
        J = wp.float64(1.0) + jm1
        trC2 = wp.float64(2.0) * (h00 + h11) + h00 * h00 + h01 * h01 + h10 * h10 + h11 * h11  # tr(F^T F) - 2
        # J^2 - 1 - 2 ln J and trC - 2 - 2 ln J are differences of O(eps) terms: regroup them
        w_dev = wp.float64(0.5) * wp.float64(mu) * (trC2 - wp.float64(2.0) * lnJ)
        w_vol = wp.float64(0.25) * wp.float64(lam) * (jm1 * (J + wp.float64(1.0)) - wp.float64(2.0) * lnJ)
        return w_dev + w_vol

    @wp.func
    def displacement_gradient(dX1: V, dX2: V, du1: V, du2: V):
        Dm_inv, det = reference_inverse(dX1, dX2)
        return M(du1[0], du2[0], du1[1], du2[1]) * Dm_inv, det

    return types.SimpleNamespace(
        perp_out=perp_out,
        reference_inverse=reference_inverse,
        min_altitude=min_altitude,
        cauchy_stress=cauchy_stress,
        rate_of_deformation=rate_of_deformation,
        element_forces=element_forces,
        energy_density=energy_density,
        displacement_gradient=displacement_gradient,
    )
