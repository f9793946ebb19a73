"""Independent numpy reference for the distributed-potential contact of two triangles.

Used by the tests to check ``warpfdem.kernels.contact_geometry`` by a different route
(spec section 5). Pure numpy, no Warp; slow, float64, for testing only.

Potential of a CCW triangle at P: ``phi(P) = 3 * min_k lambda_k(P)`` inside (the
barycentric coordinates ``lambda_k = A_k / A``), 0 outside. The force on the contactor
``c`` from the target ``t`` is ``F_c = p_n * integral_{c ∩ t} (grad phi_c - grad phi_t) dA``,
``F_t = -F_c``.

Two routes:

(a) :func:`reference_total_force` integrates over the area, with no boundary integral:
    ``grad phi`` is constant on each of the three sub-triangles (centroid, edge k) of a
    triangle (``3 grad lambda_k``, where ``lambda_k`` is the smallest), so
    ``integral_O grad phi_c dA = sum_k 3 grad lambda_k^c * area(C_k ∩ t)`` with ``C_k``
    the sub-triangles of c, and likewise for t. The areas come from Sutherland-Hodgman
    clipping of convex polygons.

(b) :func:`reference_pair_forces` gives the six nodal forces by composite Gauss-Legendre
    quadrature along each edge: the line load ``-p_n phi_B n_A`` on edge e of triangle A
    (B the other triangle; ``n_A`` the outward normal of A) is split onto the edge's
    nodes with the linear shape functions and its reaction onto B's nodes with B's
    barycentric coordinates at each quadrature point. The quadrature covers the part of
    the edge inside B (found by Sutherland-Hodgman clipping of the segment), but the
    kinks of phi_B (where the min switches sub-triangle) are not located: the error is
    O(h^2) in the subinterval length, about 1e-7 relative for the default 1024
    subintervals.
"""

import numpy as np

_GL3_X = np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
_GL3_W = np.array([5.0, 8.0, 5.0]) / 9.0


def _as_tri(x):
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3, 2):
        raise ValueError(f"a triangle is a (3, 2) array of vertices, got shape {x.shape}")
    return x


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_area(poly):
    """Signed area of a polygon given as an (n, 2) array (positive when CCW)."""
    poly = np.asarray(poly, dtype=np.float64)
    if len(poly) < 3:
        return 0.0
    return 0.5 * float(np.sum(_cross(poly, np.roll(poly, -1, axis=0))))


def barycentric(tri, p):
    """Barycentric coordinates (..., 3) of points p (..., 2) in the triangle tri (3, 2)."""
    tri = _as_tri(tri)
    p = np.asarray(p, dtype=np.float64)
    area2 = _cross(tri[1] - tri[0], tri[2] - tri[0])
    lam = [_cross(tri[(k + 2) % 3] - tri[(k + 1) % 3], p - tri[(k + 1) % 3]) / area2 for k in range(3)]
    return np.stack(lam, axis=-1)


def potential(tri, p):
    """phi = 3 * min_k lambda_k inside the triangle, 0 outside."""
    return 3.0 * np.maximum(0.0, barycentric(tri, p).min(axis=-1))


def clip_convex(subject, clip):
    """Sutherland-Hodgman: the part of polygon ``subject`` inside the convex CCW polygon ``clip``."""
    out = [np.asarray(v, dtype=np.float64) for v in subject]
    clip = np.asarray(clip, dtype=np.float64)
    n = len(clip)
    for i in range(n):
        if not out:
            break
        a, b = clip[i], clip[(i + 1) % n]
        e = b - a

        def side(p):
            return e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0])

        inp = out
        out = []
        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0.0:
                out.append(p)
            if (sp >= 0.0) != (sq >= 0.0):
                t = sp / (sp - sq)
                out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 2)


def sub_triangles(tri):
    """The three sub-triangles (centroid, vertex k+1, vertex k+2), where phi = 3 lambda_k,
    and the constant gradient of phi on each, ``3 grad lambda_k``."""
    tri = _as_tri(tri)
    g = tri.mean(axis=0)
    area2 = _cross(tri[1] - tri[0], tri[2] - tri[0])
    subs, grads = [], []
    for k in range(3):
        p, q = tri[(k + 1) % 3], tri[(k + 2) % 3]
        e = q - p
        subs.append(np.array([g, p, q]))
        grads.append(3.0 * np.array([-e[1], e[0]]) / area2)
    return subs, grads


def overlap_polygon(xc, xt):
    """The overlap polygon of two CCW triangles."""
    return clip_convex(_as_tri(xc), _as_tri(xt))


def reference_total_force(xc, xt, p_n):
    """Route (a): total force [N/m] on the contactor, p_n * area integral over the overlap
    of (grad phi_c - grad phi_t). The force on the target is its negative."""
    xc, xt = _as_tri(xc), _as_tri(xt)
    f = np.zeros(2)
    subs, grads = sub_triangles(xc)
    for s, g in zip(subs, grads):
        f += g * signed_area(clip_convex(s, xt))
    subs, grads = sub_triangles(xt)
    for s, g in zip(subs, grads):
        f -= g * signed_area(clip_convex(s, xc))
    return p_n * f


def _clipped_range(a, b, tri):
    """Parameter range [s0, s1] of the segment a -> b inside tri, from Sutherland-Hodgman
    clipping of the two-point polygon (a, b); None when the segment misses tri."""
    pts = clip_convex(np.array([a, b]), tri)
    if len(pts) == 0:
        return None
    m = b - a
    s = (pts - a) @ m / (m @ m)
    return max(0.0, float(s.min())), min(1.0, float(s.max()))


def _edge_loads(xa, xb, p_n, n_sub):
    """Nodal forces from the line loads on the edges of A inside B and their reactions on B."""
    fa = np.zeros((3, 2))
    fb = np.zeros((3, 2))
    # composite Gauss-Legendre nodes on [0, 1]
    left = np.arange(n_sub) / n_sub
    u = (left[:, None] + (0.5 + 0.5 * _GL3_X[None, :]) / n_sub).ravel()
    wu = np.tile(0.5 * _GL3_W / n_sub, n_sub)
    for i in range(3):
        a, b = xa[i], xa[(i + 1) % 3]
        m = b - a
        if m @ m == 0.0:
            continue
        rng = _clipped_range(a, b, xb)
        if rng is None or rng[1] <= rng[0]:
            continue
        s = rng[0] + (rng[1] - rng[0]) * u
        w = (rng[1] - rng[0]) * wu
        nvec = np.array([m[1], -m[0]])  # outward normal times edge length (CCW)
        p = a[None, :] + s[:, None] * m[None, :]
        phi = potential(xb, p)
        lam = barycentric(xb, p)
        fa[i] -= p_n * nvec * np.sum(w * phi * (1.0 - s))
        fa[(i + 1) % 3] -= p_n * nvec * np.sum(w * phi * s)
        fb += p_n * np.sum((w * phi)[:, None] * lam, axis=0)[:, None] * nvec[None, :]
    return fa, fb


def reference_pair_forces(xc, xt, p_n, n_sub=1024):
    """Route (b): nodal forces ``(f_c, f_t)``, two (3, 2) arrays [N/m], by fine quadrature
    along the edges (see the module docstring)."""
    xc, xt = _as_tri(xc), _as_tri(xt)
    fc1, ft1 = _edge_loads(xc, xt, p_n, n_sub)
    ft2, fc2 = _edge_loads(xt, xc, p_n, n_sub)
    return fc1 + fc2, ft1 + ft2
