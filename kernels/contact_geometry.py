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
``s in [0, 1]``. The barycentric coordinates of B are linear in ``s``:
``lambda(s) = lambda(a) + s (lambda(b) - lambda(a))``, with ``lambda`` of each vertex of A
computed once and shared by its two edges. The edge is clipped to the part inside B
(``lambda_k >= 0``, Liang-Barsky), the clipped interval is split at the (at most three)
parameters where ``lambda_i = lambda_j``; on each piece ``phi_B`` is linear, so the two
moments ``I_0 = integral phi_B ds`` and ``I_1 = integral phi_B s ds`` are exact from the
piece's end values (trapezoid for ``I_0``, the linear-times-linear rule for ``I_1``).
Every other integrand is linear in ``s`` too, so it follows from the two moments:
``integral phi_B (1 - s) = I_0 - I_1``, ``integral phi_B s = I_1`` (the shape functions
``N_a = 1 - s``, ``N_b = s`` of the edge) and
``integral phi_B lambda_k = lambda_k(a) I_0 + (lambda_k(b) - lambda_k(a)) I_1``.
With ``m = (b - a)`` rotated clockwise, ``(m_y, -m_x)`` (outward normal of a CCW
triangle's edge, length = edge length, so ``ds = |b - a| ds_param`` is folded in and no
square root is needed), the nodal forces are::

    f_a     += -p_n (m_y, -m_x) integral_0^1 phi_B (1 - s) ds
    f_b     += -p_n (m_y, -m_x) integral_0^1 phi_B s ds
    f_B[k]  += +p_n (m_y, -m_x) integral_0^1 phi_B lambda_k^B ds     (k = 0, 1, 2)

(first moment on the edge's two nodes, reaction through the barycentric coordinates
of B at every point). This is done for the three contactor edges against the target
and for the three target edges against the contactor.

Conservation. At every point of an edge the five weights sum to zero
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
    - ``edge_moments(la, lb) -> V``: the exact moments ``(I_0, I_1)`` of ``phi_B`` over the
      edge parameter ``s in [0, 1]``, from the barycentric coordinates (in B) of the edge's
      ends. Multiply by the edge length for the physical integral.
    - ``pair_forces(xc0, xc1, xc2, xt0, xt1, xt2, p_n) -> (fc0, fc1, fc2, ft0, ft1, ft2)``
    - ``pair_forces_kernel(xc, xt, p_n, f_c, f_t)``: one thread per pair; arrays of
      shape ``[pairs, 3]`` and dtype ``V``.

    Cached per scalar type, so repeated calls return the same functions.
    """
    if scalar not in (wp.float32, wp.float64):
        raise TypeError(f"scalar must be wp.float32 or wp.float64, got {scalar!r}")

    V = wp.types.vector(2, scalar)
    V3 = wp.types.vector(3, scalar)

    @wp.func
    def cross2(a: V, b: V) -> scalar:
        return a[0] * b[1] - a[1] * b[0]

    @wp.func
    def barycentric(p: V, t0: V, t1: V, t2: V, inv_area2: scalar) -> V3:
        """Barycentric coordinates of p in the triangle (t0, t1, t2), 1/(doubled area) given."""
        return V3(cross2(t2 - t1, p - t1), cross2(t0 - t2, p - t2), cross2(t1 - t0, p - t0)) * inv_area2

    @wp.func
    def clip(l: scalar, dl: scalar, lo: scalar, hi: scalar):
        """Shrink [lo, hi] to where l + s dl >= 0 (one barycentric coordinate along the edge)."""
        new_lo = lo
        new_hi = hi
        if dl != scalar(0.0):
            root = -l / dl
            if dl > scalar(0.0):
                new_lo = wp.max(lo, root)
            else:
                new_hi = wp.min(hi, root)
        elif l < scalar(0.0):
            new_hi = scalar(-1.0)  # parallel to that edge and outside: empty
        return new_lo, new_hi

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
    def potential(s: scalar, la: V3, dl: V3) -> scalar:
        """phi_B at edge parameter s: 3 max(0, min_k lambda_k)."""
        lam = la + s * dl
        return scalar(3.0) * wp.max(scalar(0.0), wp.min(lam[0], wp.min(lam[1], lam[2])))

    @wp.func
    def piece(s0: scalar, s1: scalar, p0: scalar, p1: scalar) -> V:
        """(2 integral phi ds, 6 integral phi s ds) over [s0, s1] where phi is linear from p0 to p1
        (the factors are taken out once per edge)."""
        h = s1 - s0
        return V(h * (p0 + p1), h * (p0 * (scalar(2.0) * s0 + s1) + p1 * (s0 + scalar(2.0) * s1)))

    @wp.func
    def edge_moments(la: V3, lb: V3) -> V:
        """(I_0, I_1) = integral over s in [0, 1] of phi_B (1, s) along the edge whose ends have
        barycentric coordinates la, lb in B."""
        dl = lb - la
        # clip s in [0, 1] to the part inside B (Liang-Barsky)
        lo = scalar(0.0)
        hi = scalar(1.0)
        lo, hi = clip(la[0], dl[0], lo, hi)
        lo, hi = clip(la[1], dl[1], lo, hi)
        lo, hi = clip(la[2], dl[2], lo, hi)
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

        # phi_B is linear on each of the pieces [lo,k0],[k0,k1],[k1,k2],[k2,hi]
        p_lo = potential(lo, la, dl)
        p_k0 = potential(k0, la, dl)
        p_k1 = potential(k1, la, dl)
        p_k2 = potential(k2, la, dl)
        p_hi = potential(hi, la, dl)
        m = piece(lo, k0, p_lo, p_k0) + piece(k0, k1, p_k0, p_k1) + piece(k1, k2, p_k1, p_k2) + piece(
            k2, hi, p_k2, p_hi)
        return V(scalar(0.5) * m[0], m[1] * (scalar(1.0) / scalar(6.0)))

    @wp.func
    def edge_load(a: V, b: V, la: V3, lb: V3, p_n: scalar):
        """Nodal forces of the line load that edge a -> b (of a CCW triangle, ends at barycentric
        coordinates la, lb of the other triangle) carries inside it: on a, b, then the reactions
        on the other triangle's 3 nodes."""
        m = edge_moments(la, lb)
        e = b - a
        g = p_n * V(e[1], -e[0])  # p_n * outward normal * edge length
        w = la * m[0] + (lb - la) * m[1]  # integral phi_B lambda_k ds
        return -(m[0] - m[1]) * g, -m[1] * g, w[0] * g, w[1] * g, w[2] * g

    @wp.func
    def edges_inside(a0: V, a1: V, a2: V, b0: V, b1: V, b2: V, p_n: scalar):
        """Line loads of triangle A's three edges inside B: forces on A's nodes, then the reactions on B's."""
        zero = V()
        area2 = cross2(b1 - b0, b2 - b0)
        if area2 <= scalar(0.0):  # degenerate or inverted B carries no potential
            return zero, zero, zero, zero, zero, zero
        inv = scalar(1.0) / area2
        l0 = barycentric(a0, b0, b1, b2, inv)
        l1 = barycentric(a1, b0, b1, b2, inv)
        l2 = barycentric(a2, b0, b1, b2, inv)
        fa0, fa1, r0, r1, r2 = edge_load(a0, a1, l0, l1, p_n)
        g1, g2, q0, q1, q2 = edge_load(a1, a2, l1, l2, p_n)
        h2, h0, s0, s1, s2 = edge_load(a2, a0, l2, l0, p_n)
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
        edge_moments=edge_moments,
        pair_forces=pair_forces,
        pair_forces_kernel=pair_forces_kernel,
    )
