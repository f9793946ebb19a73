"""Narrow phase of the distributed-potential contact (spec section 5).

Checks ``warpfdem.kernels.contact_geometry`` (Warp, both precisions) against analytic
values and against the independent numpy reference ``warpfdem.contact_reference``.
Each precision's kernel is compiled once; each check is one launch over many pairs.

Relative errors are measured against the pair's largest nodal force magnitude.
"""


import numpy as np
import pytest
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

wp.config.quiet = True



from warpfdem import contact_reference as ref  # noqa: E402
from warpfdem.kernels.contact_geometry import make_contact_geometry  # noqa: E402


_NP = {wp.float32: np.float32, wp.float64: np.float64}


def pair_forces(xc, xt, p_n, scalar=wp.float64, device="cpu"):
    """One launch over all pairs: xc, xt (pairs, 3, 2) -> f_c, f_t (pairs, 3, 2) float64."""
    cg = make_contact_geometry(scalar)
    npt = _NP[scalar]
    xc = np.ascontiguousarray(xc, dtype=npt)
    xt = np.ascontiguousarray(xt, dtype=npt)
    n = xc.shape[0]
    a = wp.array(xc, dtype=cg.V, device=device)
    b = wp.array(xt, dtype=cg.V, device=device)
    fc = wp.zeros((n, 3), dtype=cg.V, device=device)
    ft = wp.zeros((n, 3), dtype=cg.V, device=device)
    wp.launch(cg.pair_forces_kernel, dim=n, inputs=[a, b, scalar(p_n), fc, ft], device=device)
    return fc.numpy().astype(np.float64), ft.numpy().astype(np.float64)


def _scale(fc, ft):
    return np.abs(np.concatenate([fc, ft], axis=1)).max(axis=(1, 2))


def _moment(xc, xt, fc, ft):
    x = np.concatenate([xc, xt], axis=1)
    f = np.concatenate([fc, ft], axis=1)
    return (x[..., 0] * f[..., 1] - x[..., 1] * f[..., 0]).sum(axis=1)


def _ccw(t):
    return t if ref.signed_area(t) > 0 else t[[0, 2, 1]]


def _random_tri(rng, center, size, min_area=0.05):
    while True:
        t = center + size * rng.uniform(-1.0, 1.0, (3, 2))
        if abs(ref.signed_area(t)) > min_area * size**2:
            return _ccw(t)


def _random_pairs(rng, n, size=1.0, center=(0.0, 0.0), spread=1.0):
    center = np.asarray(center, dtype=np.float64)
    xc = np.array([_random_tri(rng, center, size) for _ in range(n)])
    xt = np.array([_random_tri(rng, center + spread * size * rng.uniform(-1, 1, 2), size) for _ in range(n)])
    return xc, xt


# ----------------------------------------------------------------------------------------
# analytic cases


def _flat_integral(d):
    """integral of phi_t along y = d across T = (0,0),(1,0),(0,1)."""
    return 3.0 * d * (1.0 - 2.0 * d) if d <= 1.0 / 3.0 else 0.75 * (1.0 - d) ** 2


def test_flat_edge_in_target_analytic(device):
    """A large contactor's horizontal top edge cuts the target at depth d.

    Target T = (0,0),(1,0),(0,1): lambda = (1-x-y, x, y), phi_t = 3 min(x, y, 1-x-y).
    Contactor C = (H,d),(-H,d),(0,d-H), H = 8, CCW, top edge y = d with outward normal
    +y. The overlap is the strip 0 <= y <= d of T (area d - d^2/2).

    Contactor edge inside T (the segment y = d, 0 <= x <= 1-d): phi_t = 3 min(x, d,
    1-d-x). For d <= 1/3 it rises linearly to 3d over [0, d], stays at 3d until
    x = 1-2d, falls to 0 at x = 1-d: integral 3(d^2/2 + d(1-3d) + d^2/2) = 3d(1-2d).
    For d >= 1/3 the plateau vanishes (tent of height 3(1-d)/2 on a base 1-d):
    integral 3(1-d)^2/4. Load on C: -p_n (0, 1) times that.

    Target edges inside C: phi_c = 3 (d-y)/H there (the overlap lies in C's top
    sub-triangle, whose boundary lines from C's centroid (0, d-H/3) pass below y = 0 for
    0 <= x <= 1). Bottom edge (y = 0, length 1, normal (0,-1)): integral 3d/H. Left edge
    (x = 0, y in [0,d], normal (-1,0)): 3d^2/(2H). Hypotenuse (length d*sqrt 2, normal
    (1,1)/sqrt 2): 3d^2 sqrt(2)/(2H). Their loads on T are -p_n n_t times these, sum
    (0, 3d/H - 3d^2/(2H)); the reaction on C is the negative. So

        F_c = -p_n (0, I(d) + (3d/H)(1 - d/2)),  F_t = -F_c,

    which the area route also gives: grad phi_c = (0, -3/H) times the overlap area.
    F_c points down: it pushes the contactor out of the target (repulsive).
    """
    H = 8.0
    p_n = 3.0e9
    ds = np.array([1.0 / 16, 1.0 / 8, 0.2, 0.25, 1.0 / 3, 0.5, 0.75, 0.9])
    xc = np.array([[[H, d], [-H, d], [0.0, d - H]] for d in ds])
    xt = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]] * len(ds))
    fc, ft = pair_forces(xc, xt, p_n, wp.float64, device)
    expected = -p_n * np.array([_flat_integral(d) + 3.0 * d / H * (1.0 - 0.5 * d) for d in ds])
    Fc, Ft = fc.sum(axis=1), ft.sum(axis=1)
    np.testing.assert_allclose(Fc[:, 1], expected, rtol=1e-10, atol=0)
    np.testing.assert_allclose(Ft[:, 1], -expected, rtol=1e-10, atol=0)
    assert np.all(np.abs(Fc[:, 0]) <= 1e-12 * np.abs(expected))
    assert np.all(Fc[:, 1] < 0)


def test_contained_in_one_sub_triangle_analytic(device):
    """Full containment. A small contactor C inside the target T, entirely in T's
    sub-triangle k (where phi_t = 3 lambda_k). No target edge is inside C, and
    integral_C grad phi_c dA = closed boundary integral of phi_c n ds over C's own
    boundary = 0, so F_c = -p_n area(C) 3 grad lambda_k, with
    grad lambda_k = (-e_y, e_x)/(2A), e the edge opposite vertex k.

    T = (0,0),(4,0),(0,4) (2A = 16); C near (2, 0.5) lies in the bottom sub-triangle
    (vertex 2 opposite, lambda_2 = y/4): grad phi_t = (0, 3/4), F_c = -p_n a_C (0, 3/4).
    Also the roles swapped: the big triangle as contactor gives the opposite forces.
    """
    p_n = 1.0e3
    xt = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    xc = np.array([[1.75, 0.25], [2.25, 0.375], [2.0, 0.75]])
    a_c = ref.signed_area(xc)
    fc, ft = pair_forces(np.array([xc, xt]), np.array([xt, xc]), p_n, wp.float64, device)
    expected = -p_n * a_c * np.array([0.0, 0.75])
    np.testing.assert_allclose(fc[0].sum(axis=0), expected, rtol=1e-12, atol=1e-12 * p_n)
    np.testing.assert_allclose(ft[0].sum(axis=0), -expected, rtol=1e-12, atol=1e-12 * p_n)
    np.testing.assert_allclose(ft[1], fc[0], rtol=1e-12, atol=1e-12 * p_n)
    np.testing.assert_allclose(fc[1], ft[0], rtol=1e-12, atol=1e-12 * p_n)


# ----------------------------------------------------------------------------------------
# random pairs against the reference


@pytest.fixture(scope="module")
def random_pairs():
    rng = np.random.default_rng(20240611)
    xc, xt = _random_pairs(rng, 300, size=1.0, center=(0.3, -0.2), spread=1.2)
    return xc, xt


def test_random_pairs_against_reference(random_pairs, device):
    """Hundreds of random pairs (float64): the six nodal forces sum to zero; the total
    on the contactor equals the area integral (route a, polygon clipping of the
    sub-triangles); the nodal forces match the edge quadrature (route b); pairs that
    do not overlap get exactly zero."""
    xc, xt = random_pairs
    p_n = 2.5e10
    fc, ft = pair_forces(xc, xt, p_n, wp.float64, device)
    assert np.all(np.isfinite(fc)) and np.all(np.isfinite(ft))
    scale = _scale(fc, ft)
    area = np.array([ref.signed_area(ref.overlap_polygon(a, b)) for a, b in zip(xc, xt)])
    hit = area > 0
    assert 80 < hit.sum() < len(xc) - 50  # both kinds are well represented
    assert np.all(scale[~hit] == 0.0)
    assert np.all(scale[hit] > 0.0)

    s = scale[hit]
    imbalance = np.abs(fc.sum(axis=1) + ft.sum(axis=1)).max(axis=1)[hit]
    assert np.all(imbalance <= 1e-12 * s)

    total = np.array([ref.reference_total_force(a, b, p_n) for a, b in zip(xc[hit], xt[hit])])
    err_total = np.abs(fc[hit].sum(axis=1) - total).max(axis=1)
    assert np.all(err_total <= 1e-9 * s), err_total.max() / s[np.argmax(err_total / s)]

    rc, rt = zip(*(ref.reference_pair_forces(a, b, p_n) for a, b in zip(xc[hit], xt[hit])))
    err_nodal = np.abs(np.concatenate([fc[hit] - np.array(rc), ft[hit] - np.array(rt)], axis=1)).max(axis=(1, 2))
    assert np.all(err_nodal <= 1e-6 * s), (err_nodal / s).max()


def test_angular_momentum_conserved(random_pairs, device):
    """The total moment of the six nodal forces vanishes to rounding, by construction:
    each line load and its reaction act at the same point, and both distributions
    reproduce that point (N_a a + N_b b = x = sum_k lambda_k t_k), so the nodal moments
    equal the (cancelling) moments of the loads. Checked about the origin, with the
    pairs also moved far from it."""
    xc, xt = random_pairs
    for shift in (np.zeros(2), np.array([37.0, -12.0])):
        fc, ft = pair_forces(xc + shift, xt + shift, 1.0e9, wp.float64, device)
        scale = _scale(fc, ft)
        arm = np.abs(np.concatenate([xc, xt], axis=1) + shift).max(axis=(1, 2))
        mom = _moment(xc + shift, xt + shift, fc, ft)
        assert np.all(np.abs(mom) <= 1e-13 * scale * arm)


# ----------------------------------------------------------------------------------------
# separation, touching, degenerate configurations

_UNIT = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


def _touching_and_separated():
    t = _UNIT
    cases = [
        # separated
        np.array([[3.0, 3.0], [4.0, 3.0], [3.0, 4.0]]),
        np.array([[0.5, 0.5 + 1e-9], [2.0, 0.6], [0.6, 2.0]]),  # just off the hypotenuse
        # shared edge (the other half of the unit square)
        np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
        # shared vertex only
        np.array([[1.0, 0.0], [2.0, 0.0], [1.0, 1.0]]),
        np.array([[0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])[[0, 2, 1]],
        # collinear edges, partly coincident, on opposite sides
        np.array([[0.5, 0.0], [1.5, -1.0], [1.5, 0.0]]),
        np.array([[-0.5, 0.0], [0.5, -0.5], [0.5, 0.0]]),
        # vertex touching an edge interior, from outside
        np.array([[0.5, 0.0], [1.0, -1.0], [1.5, -0.25]]),
        np.array([[0.0, 0.5], [-1.0, 0.0], [-1.0, 1.0]]),
        # edge touching the target's vertex
        np.array([[1.0, -1.0], [1.0, 1.0], [2.0, 0.0]])[[0, 2, 1]],
    ]
    cases = [_ccw(c) for c in cases]
    return np.array(cases), np.array([t] * len(cases))


@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
def test_zero_force_when_separated_or_touching(scalar, device):
    """Separated, shared edge, shared vertex, collinear edges, vertex on an edge: no
    overlap area, so no force (exact zero: phi vanishes on the touching edges), in both
    roles and both precisions, no NaN."""
    xc, xt = _touching_and_separated()
    for a, b in ((xc, xt), (xt, xc)):
        fc, ft = pair_forces(a, b, 1.0e10, scalar, device)
        assert np.all(np.isfinite(fc)) and np.all(np.isfinite(ft))
        np.testing.assert_array_equal(fc, 0.0)
        np.testing.assert_array_equal(ft, 0.0)


def test_identical_triangles_give_zero(device):
    """Exactly coincident triangles: every edge of each lies on the other's boundary
    where the other's potential vanishes, and the area integral of grad phi_c - grad
    phi_t is zero: no force (a property of the formulation worth knowing, not a
    numerical accident)."""
    t = np.array([_UNIT, _UNIT * 2.0 + 0.25, np.array([[0.0, 0.0], [3.0, 1.0], [1.0, 2.0]])])
    fc, ft = pair_forces(t, t, 1.0e10, wp.float64, device)
    assert np.all(np.abs(fc) <= 1e-6) and np.all(np.abs(ft) <= 1e-6)


_GRID = st.tuples(st.integers(0, 3), st.integers(0, 3))


@st.composite
def _grid_pair(draw):
    """Triangles with vertices on a 4x4 integer grid: coincident vertices, collinear
    and coincident edges, edges through vertices, containment all occur often."""
    c = draw(st.builds(np.array, st.lists(_GRID, min_size=3, max_size=3)).map(lambda a: a.astype(np.float64)))
    t = draw(st.builds(np.array, st.lists(_GRID, min_size=3, max_size=3)).map(lambda a: a.astype(np.float64)))
    return c, t


@settings(max_examples=120, deadline=None, database=None)
@given(pair=_grid_pair(), scale=st.sampled_from([1.0, 0.5, 1e-3]))
def test_degenerate_grid_pairs(pair, scale):
    """Integer-grid pairs (scaled): finite in both precisions, balanced, torque-free,
    and equal to the reference (float64). Tolerances: relative to the pair's largest
    nodal force, plus a floor at the rounding level of the force scale p_n * length
    (touching configurations give forces of that size, in the reference too)."""
    c, t = pair
    if ref.signed_area(c) == 0.0 or ref.signed_area(t) == 0.0:
        return
    c, t = _ccw(c) * scale, _ccw(t) * scale
    p_n = 1.0e10
    xc, xt = c[None], t[None]
    fc, ft = pair_forces(xc, xt, p_n, wp.float64)
    f32c, f32t = pair_forces(xc, xt, p_n, wp.float32)
    assert np.all(np.isfinite(fc)) and np.all(np.isfinite(ft))
    assert np.all(np.isfinite(f32c)) and np.all(np.isfinite(f32t))
    s = _scale(fc, ft)[0]
    bound = p_n * scale  # force scale: p_n * length
    assert np.abs(fc.sum(axis=1) + ft.sum(axis=1)).max() <= 1e-12 * s
    assert abs(_moment(xc, xt, fc, ft)[0]) <= 1e-12 * s * 3.0 * scale
    floor = 1e-14 * bound
    total = ref.reference_total_force(c, t, p_n)
    assert np.abs(fc[0].sum(axis=0) - total).max() <= 1e-9 * s + floor
    rc, rt = ref.reference_pair_forces(c, t, p_n, n_sub=256)
    assert np.abs(np.concatenate([fc[0] - rc, ft[0] - rt])).max() <= 1e-5 * s + floor
    assert np.abs(np.concatenate([f32c - fc, f32t - ft])).max() <= 1e-5 * s + 1e-6 * bound


# ----------------------------------------------------------------------------------------
# precision


def test_float32_small_triangles_at_offset(device):
    """Triangles of size 1e-3 m at coordinates ~0.05 m, p_n = 1e10 Pa. Both precisions
    get the same (float32-representable) input coordinates, so the difference measures
    the kernels' arithmetic: thanks to the local origin it stays below 1e-4 of the
    pair's force (about 3e-5 worst case seen, 1e-5 once the overlap exceeds 1 % of a
    triangle).

    Not asserted, for information: rounding the float64 coordinates to float32 first
    (~2e-9 m at 0.05 m) changes the forces of shallow contacts by up to ~1e-3 relative.
    That is the input's resolution, not the kernel's; see the spec on storing X and u
    separately."""
    rng = np.random.default_rng(7)
    n = 1000
    h = 1.0e-3
    xc = np.empty((n, 3, 2))
    xt = np.empty((n, 3, 2))
    for i in range(n):
        c = rng.uniform(0.04, 0.06, 2)
        xc[i] = _random_tri(rng, c, h)
        xt[i] = _random_tri(rng, c + h * rng.uniform(-1, 1, 2), h)
    xc = xc.astype(np.float32).astype(np.float64)
    xt = xt.astype(np.float32).astype(np.float64)
    p_n = 1.0e10
    fc64, ft64 = pair_forces(xc, xt, p_n, wp.float64, device)
    fc32, ft32 = pair_forces(xc, xt, p_n, wp.float32, device)
    assert np.all(np.isfinite(fc32)) and np.all(np.isfinite(ft32))
    scale = _scale(fc64, ft64)
    area = np.array([ref.signed_area(ref.overlap_polygon(a, b)) for a, b in zip(xc, xt)])
    a_min = np.minimum([ref.signed_area(a) for a in xc], [ref.signed_area(b) for b in xt])
    sel = area > 1e-4 * a_min
    assert sel.sum() > 300
    diff = np.abs(np.concatenate([fc32 - fc64, ft32 - ft64], axis=1)).max(axis=(1, 2))
    assert np.all(diff[sel] < 1e-4 * scale[sel]), (diff[sel] / scale[sel]).max()
    # no overlap -> exactly zero in float32 too
    none = area == 0
    assert np.all(fc32[none] == 0) and np.all(ft32[none] == 0)


# ----------------------------------------------------------------------------------------
# monotonicity


def test_deeper_penetration_larger_force(device):
    """A contactor's vertex pushed into the target's top edge (target height 1.5): the
    repulsive normal force grows monotonically with depth up to 0.75 (half the target's
    height). For a flat edge cutting the target (test_flat_edge_in_target_analytic) it
    grows up to about a quarter of the target's height.

    Not monotonic beyond: the flat-edge force peaks near d = 0.27 (3d(1 - 2d) falls as
    the chord shortens) and the vertex case flattens near the bottom of the target. This
    is a property of the potential formulation (deep overlaps are meant to be prevented
    by a large enough p_n), asserted below as documented behaviour."""
    depths = np.linspace(0.0, 0.75, 31)
    xt = np.array([[[-1.0, 0.0], [0.0, -1.5], [1.0, 0.0]]] * len(depths))
    xc = np.array([[[0.1, -d], [0.6, 1.0], [-0.5, 1.0]] for d in depths])
    fc, ft = pair_forces(xc, xt, 1.0e9, wp.float64, device)
    fy = fc.sum(axis=1)[:, 1]  # +y pushes the contactor out of the target
    assert fy[0] == 0.0
    assert np.all(np.diff(fy) > 0.0)

    H = 8.0
    ds = np.linspace(0.0, 0.25, 26)
    xc = np.array([[[H, d], [-H, d], [0.0, d - H]] for d in ds])
    xt = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]] * len(ds))
    fc, _ = pair_forces(xc, xt, 1.0e9, wp.float64, device)
    fn = -fc.sum(axis=1)[:, 1]  # -y pushes the contactor out of the target
    assert np.all(np.diff(fn) > 0.0)

    # documented non-monotonic behaviour of deep flat overlaps
    fc, _ = pair_forces(np.array([[[H, d], [-H, d], [0.0, d - H]] for d in (0.25, 0.5)]),
                        np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]] * 2), 1.0e9, wp.float64, device)
    assert -fc[1].sum(axis=0)[1] < -fc[0].sum(axis=0)[1]
