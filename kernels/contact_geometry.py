"""Narrow phase of Munjiza's distributed-potential contact between two triangles.

Warp functions only (no Python-side state), generic over the float type through the
factory :func:`make_contact_geometry`. Spec: ``fdem-spec.md`` section 5.

Formulation
-----------
The potential of a counter-clockwise triangle with vertices ``t0, t1, t2`` and doubled
area ``2A`` at a point ``P`` is::

    phi(P) = min_k 3 * A_k(P) / A = 3 * min_k lambda_k(P),

with ``A_k`` the signed area of the sub-triangle formed by ``P`` and the edge opposite
vertex ``k``, i.e. ``lambda_k`` the barycentric coordinates. ``phi = 1`` at the
centroid, ``0`` on the edges; outside the triangle it is taken as 0 (implemented as
``3 * max(0, min_k lambda_k)``, which is continuous, piecewise linear and concave
inside). The min switches sub-triangle on the three segments centroid-vertex
(``lambda_i = lambda_j``).

The force on the contactor ``c`` from the target ``t`` is (per unit thickness, N/m)::

    F_c = p_n * integral_{O} (grad phi_c - grad phi_t) dA,        F_t = -F_c,

``O = c ∩ t`` the overlap. ``phi_t`` is Lipschitz, so the divergence theorem applies::

    integral_O grad phi_t dA = boundary integral_{dO} phi_t n_O ds.

The boundary of the (convex) overlap consists of pieces of the contactor's edges lying
inside the target, and pieces of the target's edges lying inside the contactor. On the
latter ``phi_t = 0`` (they lie on the target's boundary), so only the contactor's edges
inside the target contribute, and there the outward normal of ``O`` is the outward
normal ``n_c`` of the contactor::

    -p_n integral_O grad phi_t dA = sum_{edges e of c} -p_n n_c(e) integral_{e ∩ t} phi_t ds.

So contactor edge ``e`` carries the line load ``q(x) = -p_n phi_t(x) n_c`` (along the
inward normal of the contactor: it pushes the contactor edge back out of the target,
repulsive). Symmetrically ``+p_n integral_O grad phi_c dA`` is the reaction of the line
load ``-p_n phi_c n_t`` that the target's edges inside the contactor carry. Each line
load acts on the edge that carries it, and its reaction ``-q(x)`` acts on the other
triangle at the same point ``x``.

Discretisation (exact, no quadrature error)
-------------------------------------------
For an edge ``a -> b`` of triangle A and the other triangle B, ``x(s) = a + s (b - a)``,
``s in [0, 1]``. The barycentric coordinates of B are linear in ``s``. The edge is
clipped to the part inside B (``lambda_k >= 0``, Liang-Barsky), the clipped interval is
split at the (at most three) parameters where ``lambda_i = lambda_j``; on each piece
``phi_B`` is linear, so the integrands ``phi_B * N_a``, ``phi_B * N_b`` (``N`` the
linear shape functions of the edge, ``N_a = 1 - s``, ``N_b = s``) and
``phi_B * lambda_k^B`` are quadratic in ``s`` and Simpson's rule per piece is exact.
With ``m = (b - a)`` rotated clockwise, ``(m_y, -m_x)`` (outward normal of a CCW
triangle's edge, length = edge length, so ``ds = |b - a| ds_param`` is folded in and no
square root is needed), the nodal forces are::

    f_a     += -p_n (m_y, -m_x) integral_0^1 phi_B (1 - s) ds
    f_b     += -p_n (m_y, -m_x) integral_0^1 phi_B s ds
    f_B[k]  += +p_n (m_y, -m_x) integral_0^1 phi_B lambda_k^B ds     (k = 0, 1, 2)

(first moment on the edge's two nodes, reaction through the barycentric coordinates
of B at every point). This is done for the three contactor edges against the target
and for the three target edges against the contactor.

Conservation. At every quadrature point the five weights sum to zero
(``N_a + N_b = 1 = sum_k lambda_k``), so the six nodal forces of a pair sum to zero by
construction (to rounding). Since ``N_a a + N_b b = x = sum_k lambda_k t_k``, the
moment of the nodal loads about any point equals that of the line load and its
reaction, which act at the same point with opposite signs: the six nodal forces also
have zero total moment by construction (angular momentum is conserved exactly, up to
rounding). The nodal force field is not, in general, the gradient of an energy
(energy conservation is not claimed here).

Precision. All geometry is taken relative to the target's first vertex, so in float32
triangles of size 1e-3 m at coordinates 0.05 m lose no digits to cancellation (the
inputs' own float32 quantisation, ~2e-9 m at 0.05 m, is the caller's concern: see the
spec on storing X and u separately). Divisions are guarded so degenerate cases
(parallel edges, edges through vertices, touching, zero-length edges, degenerate or
inverted triangles) give finite results; a triangle B with non-positive area yields no
force for the roles in which it is the potential-carrying triangle.

Return convention. ``pair_forces`` returns a tuple of six vec2
``(fc0, fc1, fc2, ft0, ft1, ft2)``: the forces [N/m] on the contactor's and target's
nodes, in the order of the input vertices.
"""

import functools
import types

import warp as wp


@functools.lru_cache(maxsize=None)
def make_contact_geometry(scalar):
    """Build the narrow-phase contact functions for ``scalar`` (wp.float32 or wp.float64).

    Returns a ``types.SimpleNamespace`` with

    - ``V``: ``wp.types.vector(2, scalar)``
    - ``cross2(a, b) -> scalar``
    - ``edge_integrals(a, b, t0, t1, t2) -> vector(5)``: the exact integrals over the edge
      parameter ``s in [0, 1]`` of ``phi_B * (1 - s, s, lambda_0, lambda_1, lambda_2)``,
      ``phi_B`` the potential of the CCW triangle ``(t0, t1, t2)`` along
      ``a + s (b - a)``. Multiply by the edge length for the physical integral.
    - ``edge_forces(a, b, t0, t1, t2, p_n) -> (fa, fb, f0, f1, f2)``: nodal forces from
      the line load that edge ``a -> b`` (of a CCW triangle) carries inside
      ``(t0, t1, t2)``, and its reaction on ``t0, t1, t2``.
    - ``pair_forces(xc0, xc1, xc2, xt0, xt1, xt2, p_n) -> (fc0, fc1, fc2, ft0, ft1, ft2)``
    - ``pair_forces_kernel(xc, xt, p_n, f_c, f_t)``: one thread per pair; arrays of
      shape ``[pairs, 3]`` and dtype ``V``.

    Cached per scalar type, so repeated calls return the same functions.
    """
    if scalar not in (wp.float32, wp.float64):
        raise TypeError(f"scalar must be wp.float32 or wp.float64, got {scalar!r}")

    V = wp.types.vector(2, scalar)
    V3 = wp.types.vector(3, scalar)
    V5 = wp.types.vector(5, scalar)

    @wp.func
    def cross2(a: V, b: V) -> scalar:
        return a[0] * b[1] - a[1] * b[0]

    @wp.func
    def sample(s: scalar, la: V3, lb: V3) -> V5:
        # phi_B * (N_a, N_b, lambda_0, lambda_1, lambda_2) at edge parameter s
        lam = (scalar(1.0) - s) * la + s * lb
        phi = scalar(3.0) * wp.max(scalar(0.0), wp.min(lam[0], wp.min(lam[1], lam[2])))
        return V5(phi * (scalar(1.0) - s), phi * s, phi * lam[0], phi * lam[1], phi * lam[2])

    @wp.func
    def clip_lower(la: scalar, lb: scalar, lo: scalar) -> scalar:
        # raise lo so that la + s (lb - la) >= 0 for s >= lo (only where it increases)
        den = lb - la
        r = lo
        if den > scalar(0.0):
            r = wp.max(lo, -la / den)
        return r

    @wp.func
    def clip_upper(la: scalar, lb: scalar, hi: scalar) -> scalar:
        # lower hi so that la + s (lb - la) >= 0 for s <= hi (decreasing or constant)
        den = lb - la
        r = hi
        if den < scalar(0.0):
            r = wp.min(hi, -la / den)
        elif den == scalar(0.0):
            if la < scalar(0.0):
                r = scalar(-1.0)
        return r

    @wp.func
    def crossing(da: scalar, db: scalar, lo: scalar, hi: scalar) -> scalar:
        # parameter where a linear function going from da (s=0) to db (s=1) vanishes,
        # clamped to [lo, hi]; lo if it never does (constant)
        den = da - db
        r = lo
        if den != scalar(0.0):
            r = wp.clamp(da / den, lo, hi)
        return r

    @wp.func
    def edge_integrals(a: V, b: V, t0: V, t1: V, t2: V) -> V5:
        out = V5()
        area2 = cross2(t1 - t0, t2 - t0)
        if area2 > scalar(0.0):
            inv = scalar(1.0) / area2
            la = V3(cross2(t2 - t1, a - t1), cross2(t0 - t2, a - t2), cross2(t1 - t0, a - t0)) * inv
            lb = V3(cross2(t2 - t1, b - t1), cross2(t0 - t2, b - t2), cross2(t1 - t0, b - t0)) * inv

            # clip s in [0, 1] to the part inside B (Liang-Barsky)
            lo = scalar(0.0)
            lo = clip_lower(la[0], lb[0], lo)
            lo = clip_lower(la[1], lb[1], lo)
            lo = clip_lower(la[2], lb[2], lo)
            hi = scalar(1.0)
            hi = clip_upper(la[0], lb[0], hi)
            hi = clip_upper(la[1], lb[1], hi)
            hi = clip_upper(la[2], lb[2], hi)
            lo = wp.min(lo, scalar(1.0))
            hi = wp.max(hi, lo)  # empty -> zero-length interval, 0 <= lo <= hi <= 1

            # kinks of min_k lambda_k: lambda_i = lambda_j, clamped into [lo, hi]
            k0 = crossing(la[0] - la[1], lb[0] - lb[1], lo, hi)
            k1 = crossing(la[1] - la[2], lb[1] - lb[2], lo, hi)
            k2 = crossing(la[2] - la[0], lb[2] - lb[0], lo, hi)
            # sort k0 <= k1 <= k2 (3-comparator network)
            u = wp.min(k0, k1)
            w = wp.max(k0, k1)
            k0 = u
            k1 = w
            u = wp.min(k1, k2)
            w = wp.max(k1, k2)
            k1 = u
            k2 = w
            u = wp.min(k0, k1)
            w = wp.max(k0, k1)
            k0 = u
            k1 = w

            # Simpson's rule on the four linear pieces [lo,k0],[k0,k1],[k1,k2],[k2,hi]
            half = scalar(0.5)
            f_lo = sample(lo, la, lb)
            f_k0 = sample(k0, la, lb)
            f_k1 = sample(k1, la, lb)
            f_k2 = sample(k2, la, lb)
            f_hi = sample(hi, la, lb)
            acc = (k0 - lo) * (f_lo + scalar(4.0) * sample(half * (lo + k0), la, lb) + f_k0)
            acc = acc + (k1 - k0) * (f_k0 + scalar(4.0) * sample(half * (k0 + k1), la, lb) + f_k1)
            acc = acc + (k2 - k1) * (f_k1 + scalar(4.0) * sample(half * (k1 + k2), la, lb) + f_k2)
            acc = acc + (hi - k2) * (f_k2 + scalar(4.0) * sample(half * (k2 + hi), la, lb) + f_hi)
            out = acc * (scalar(1.0) / scalar(6.0))
        return out

    @wp.func
    def edge_forces(a: V, b: V, t0: V, t1: V, t2: V, p_n: scalar):
        j = edge_integrals(a, b, t0, t1, t2)
        m = b - a
        g = p_n * V(m[1], -m[0])  # p_n * outward normal * edge length
        return -j[0] * g, -j[1] * g, j[2] * g, j[3] * g, j[4] * g

    @wp.func
    def edges_inside(a0: V, a1: V, a2: V, b0: V, b1: V, b2: V, p_n: scalar):
        """Line loads of triangle A's three edges inside B: forces on A's nodes, then the reactions on B's."""
        fa0, fa1, r0, r1, r2 = edge_forces(a0, a1, b0, b1, b2, p_n)
        g1, g2, q0, q1, q2 = edge_forces(a1, a2, b0, b1, b2, p_n)
        h2, h0, s0, s1, s2 = edge_forces(a2, a0, b0, b1, b2, p_n)
        return fa0 + h0, fa1 + g1, g2 + h2, r0 + q0 + s0, r1 + q1 + s1, r2 + q2 + s2

    @wp.func
    def pair_forces(xc0: V, xc1: V, xc2: V, xt0: V, xt1: V, xt2: V, p_n: scalar):
        # local origin: the target's first vertex (no cancellation in float32)
        c0 = xc0 - xt0
        c1 = xc1 - xt0
        c2 = xc2 - xt0
        t0 = V()
        t1 = xt1 - xt0
        t2 = xt2 - xt0

        # contactor edges inside the target (potential of the target), then the roles swapped
        fc0, fc1, fc2, ft0, ft1, ft2 = edges_inside(c0, c1, c2, t0, t1, t2, p_n)
        gt0, gt1, gt2, gc0, gc1, gc2 = edges_inside(t0, t1, t2, c0, c1, c2, p_n)
        return fc0 + gc0, fc1 + gc1, fc2 + gc2, ft0 + gt0, ft1 + gt1, ft2 + gt2

    @wp.kernel(enable_backward=False, module="unique")
    def pair_forces_kernel(
        xc: wp.array(dtype=V, ndim=2),
        xt: wp.array(dtype=V, ndim=2),
        p_n: scalar,
        f_c: wp.array(dtype=V, ndim=2),
        f_t: wp.array(dtype=V, ndim=2),
    ):
        i = wp.tid()
        fc0, fc1, fc2, ft0, ft1, ft2 = pair_forces(xc[i, 0], xc[i, 1], xc[i, 2], xt[i, 0], xt[i, 1], xt[i, 2], p_n)
        f_c[i, 0] = fc0
        f_c[i, 1] = fc1
        f_c[i, 2] = fc2
        f_t[i, 0] = ft0
        f_t[i, 1] = ft1
        f_t[i, 2] = ft2

    return types.SimpleNamespace(
        scalar=scalar,
        V=V,
        cross2=cross2,
        edge_integrals=edge_integrals,
        edge_forces=edge_forces,
        pair_forces=pair_forces,
        pair_forces_kernel=pair_forces_kernel,
    )
