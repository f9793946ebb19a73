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
    def gradient_components(dX1x: S, dX1y: S, dX2x: S, dX2y: S, du1x: S, du1y: S, du2x: S, du2y: S):
        """H = Du Dm^-1 from the edges dX = X_k - X0 [m] and du = u_k - u0 [m], in components.

        Dm^-1 = [[dX2y, -dX2x], [-dX1y, dX1x]] / det, Du = [[du1x, du2x], [du1y, du2y]].
        Returns (h00, h01, h10, h11, Dm^-1 as i00, i01, i10, i11 [1/m], det = 2 A0 [m^2]).
        """
        det = dX1x * dX2y - dX1y * dX2x
        inv = S(1.0) / det
        i00 = dX2y * inv
        i01 = -dX2x * inv
        i10 = -dX1y * inv
        i11 = dX1x * inv
        return (du1x * i00 + du2x * i10, du1x * i01 + du2x * i11, du1y * i00 + du2y * i10, du1y * i01 + du2y * i11,
                i00, i01, i10, i11, det)

    @wp.func
    def cauchy_components(h00: S, h01: S, h10: S, h11: S, lam: S, mu: S):
        """Elastic Cauchy stress (T_xx, T_xy, T_yy) [Pa] and J for the displacement gradient H = F - I."""
        jm1 = (h00 + h11) + (h00 * h11 - h01 * h10)  # J - 1, without cancellation
        J = S(1.0) + jm1
        vol = S(0.5) * lam * jm1 * (J + S(1.0)) / J  # lambda/2 (J - 1/J)
        mu_J = mu / J
        # B - I = H + H^T + H H^T
        t00 = ((h00 + h00) + (h00 * h00 + h01 * h01)) * mu_J + vol
        t01 = ((h01 + h10) + (h00 * h10 + h01 * h11)) * mu_J
        t11 = ((h11 + h11) + (h10 * h10 + h11 * h11)) * mu_J + vol
        return t00, t01, t11, J

    @wp.func
    def cauchy_stress(H: M, lam: S, mu: S):
        """Elastic Cauchy stress [Pa] and J for the displacement gradient H = F - I."""
        t00, t01, t11, J = cauchy_components(H[0, 0], H[0, 1], H[1, 0], H[1, 1], lam, mu)
        return M(t00, t01, t01, t11), J

    @wp.func
    def element_forces_components(dX1x: S, dX1y: S, dX2x: S, dX2y: S, du1x: S, du1y: S, du2x: S, du2y: S,
                                  dv1x: S, dv1y: S, dv2x: S, dv2y: S, lam: S, mu: S, visc: S):
        """element_forces() in components, without vector or matrix values.

        The CPU's chunked split step (kernels.step) evaluates it in SIMD, which a wp.vec or
        wp.mat value would prevent; element_forces wraps it. Returns (fe0x, fe0y, fe1x, fe1y,
        fe2x, fe2y, fv0x, ..., fv2y [N/m], det = 2 A0 [m^2], l2 = longest reference edge^2 [m^2]).
        """
        h00, h01, h10, h11, i00, i01, i10, i11, det = gradient_components(dX1x, dX1y, dX2x, dX2y, du1x, du1y, du2x, du2y)
        t00, t01, t11, J = cauchy_components(h00, h01, h10, h11, lam, mu)
        l2 = wp.max(wp.max(dX1x * dX1x + dX1y * dX1y, dX2x * dX2x + dX2y * dX2y),
                    (dX2x - dX1x) * (dX2x - dX1x) + (dX2y - dX1y) * (dX2y - dX1y))
        # current edges; outward normals (length = edge) of the edges opposite nodes 0, 1, 2
        e01x = dX1x + du1x
        e01y = dX1y + du1y
        e02x = dX2x + du2x
        e02y = dX2y + du2y
        n0x = e02y - e01y
        n0y = e01x - e02x
        n1x = -e02y
        n1y = e02x
        n2x = e01y
        n2y = -e01x
        half = S(0.5)
        fv0x = S(0.0)
        fv0y = S(0.0)
        fv1x = S(0.0)
        fv1y = S(0.0)
        fv2x = S(0.0)
        fv2y = S(0.0)
        if visc > S(0.0):
            # D = sym(L) [1/s], L = Dv Dm^-1 F^-1 (Dv = [[dv1x, dv2x], [dv1y, dv2y]]), times eta = visc h
            inv_J = S(1.0) / J
            f00 = (S(1.0) + h11) * inv_J
            f01 = -h01 * inv_J
            f10 = -h10 * inv_J
            f11 = (S(1.0) + h00) * inv_J
            # the velocity gradient Dv Dm^-1 (the same Dm^-1: the compiler shares it)
            a00, a01, a10, a11, j00, j01, j10, j11, det_v = gradient_components(
                dX1x, dX1y, dX2x, dX2y, dv1x, dv1y, dv2x, dv2y)
            eta = visc * (det / wp.sqrt(l2))
            d00 = (a00 * f00 + a01 * f10) * eta
            d01 = S(0.5) * ((a00 * f01 + a01 * f11) + (a10 * f00 + a11 * f10)) * eta
            d11 = (a10 * f01 + a11 * f11) * eta
            fv0x = (d00 * n0x + d01 * n0y) * half
            fv0y = (d01 * n0x + d11 * n0y) * half
            fv1x = (d00 * n1x + d01 * n1y) * half
            fv1y = (d01 * n1x + d11 * n1y) * half
            fv2x = (d00 * n2x + d01 * n2y) * half
            fv2y = (d01 * n2x + d11 * n2y) * half
        return ((t00 * n0x + t01 * n0y) * half, (t01 * n0x + t11 * n0y) * half,
                (t00 * n1x + t01 * n1y) * half, (t01 * n1x + t11 * n1y) * half,
                (t00 * n2x + t01 * n2y) * half, (t01 * n2x + t11 * n2y) * half,
                fv0x, fv0y, fv1x, fv1y, fv2x, fv2y, det, l2)

    @wp.func
    def element_forces(dX1: V, dX2: V, du1: V, du2: V, dv1: V, dv2: V, lam: S, mu: S, visc: S):
        """Elastic and viscous nodal forces [N/m] of one triangle, and its geometry.

        Inputs are edge differences from node 0: reference dX, displacement du,
        velocity dv. Returns (fe0, fe1, fe2, fv0, fv1, fv2, A0, h_min).
        """
        (fe0x, fe0y, fe1x, fe1y, fe2x, fe2y, fv0x, fv0y, fv1x, fv1y, fv2x, fv2y, det, l2) = \
            element_forces_components(dX1[0], dX1[1], dX2[0], dX2[1], du1[0], du1[1], du2[0], du2[1],
                                      dv1[0], dv1[1], dv2[0], dv2[1], lam, mu, visc)
        return (V(fe0x, fe0y), V(fe1x, fe1y), V(fe2x, fe2y), V(fv0x, fv0y), V(fv1x, fv1y), V(fv2x, fv2y),
                S(0.5) * det, det / wp.sqrt(l2))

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
        """H = F - I and det = 2 A0 [m^2] of a triangle (the one computation element_forces uses too)."""
        h00, h01, h10, h11, i00, i01, i10, i11, det = gradient_components(
            dX1[0], dX1[1], dX2[0], dX2[1], du1[0], du1[1], du2[0], du2[1])
        return M(h00, h01, h10, h11), det

    return types.SimpleNamespace(
        perp_out=perp_out,
        gradient_components=gradient_components,
        cauchy_components=cauchy_components,
        cauchy_stress=cauchy_stress,
        element_forces_components=element_forces_components,
        element_forces=element_forces,
        energy_density=energy_density,
        displacement_gradient=displacement_gradient,
    )
