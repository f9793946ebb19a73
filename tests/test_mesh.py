"""Tests of warpfdem.mesh: generators, loading, checks and repairs, edge topology.

Every test compares against an independent reference (closed-form geometry, Euler's
formula, a brute-force Python edge table, a gmsh-written file) with a stated tolerance.
"""
from __future__ import annotations

import math

import gmsh
import meshio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from warpfdem import mesh as M
from warpfdem.errors import ConfigError, MeshError

REL = 1e-12  # relative tolerance for exact-geometry identities (round-off only)


def edge_lengths(mesh, edges):
    t, e = edges[:, 0], edges[:, 1]
    p = mesh.points[mesh.triangles[t, e]]
    q = mesh.points[mesh.triangles[t, (e + 1) % 3]]
    return np.hypot(*(q - p).T)


def euler(mesh):
    """V - E + F, with E counted from the edge helpers."""
    e = len(M.interior_edges(mesh)) + len(M.boundary_edges(mesh))
    return mesh.n_nodes - e + mesh.n_triangles


def brute_force_edges(mesh):
    """Reference edge table with Python dicts: {sorted node pair: [(tri, local), ...]}."""
    table = {}
    for t, tri in enumerate(mesh.triangles.tolist()):
        for e in range(3):
            key = tuple(sorted((tri[e], tri[(e + 1) % 3])))
            table.setdefault(key, []).append((t, e))
    return table


def assert_valid(mesh):
    assert mesh.points.shape[1] == 2 and np.all(np.isfinite(mesh.points))
    assert mesh.triangles.min() >= 0 and mesh.triangles.max() < mesh.n_nodes
    assert np.all(mesh.signed_areas > 0)
    used = np.zeros(mesh.n_nodes, bool)
    used[mesh.triangles.ravel()] = True
    assert used.all()


# ------------------------------------------------------------------ gmsh generators

W, H, h = 0.05, 0.1, 0.004  # UCS-like specimen [m]; ~800 triangles


@pytest.fixture(scope="module")
def rect():
    return M.rectangle(W, H, h, seed=0, origin=(0.01, -0.02), material=3, body=2)


def test_rectangle_area_orientation_perimeter(rect):
    assert_valid(rect)  # all CCW, positive areas, compact numbering
    assert abs(rect.signed_areas.sum() - W * H) <= REL * W * H
    perim = edge_lengths(rect, M.boundary_edges(rect)).sum()
    assert abs(perim - 2 * (W + H)) <= REL * 2 * (W + H)
    assert np.all(rect.material == 3) and np.all(rect.body == 2)
    # bounding box exactly the rectangle (tolerance: round-off of the origin shift)
    lo, hi = rect.points.min(0), rect.points.max(0)
    np.testing.assert_allclose(lo, [0.01, -0.02], rtol=0, atol=1e-15)
    np.testing.assert_allclose(hi, [0.06, 0.08], rtol=0, atol=1e-15)


def test_rectangle_boundary_nodes_on_sides(rect):
    p = rect.points[M.boundary_nodes(rect)]
    d = np.min(np.abs(np.stack([p[:, 0] - 0.01, p[:, 0] - 0.06,
                                p[:, 1] + 0.02, p[:, 1] - 0.08])), axis=0)
    assert d.max() <= 1e-15


def test_rectangle_topology(rect):
    assert euler(rect) == 1  # simply connected
    ni, nb = len(M.interior_edges(rect)), len(M.boundary_edges(rect))
    assert 3 * rect.n_triangles == 2 * ni + nb
    assert np.all(M.connected_components(rect) == 0)


def test_rectangle_element_size_and_quality(rect):
    a, b = M._edge_nodes(rect.triangles)
    L = np.hypot(*(rect.points[b] - rect.points[a]).T)
    assert abs(np.median(L) / h - 1) < 0.10  # element_size honoured to 10 %
    # seeded perturbation (<= 0.15 h) keeps triangles well shaped (equilateral: 1.155)
    assert M.mesh_quality(rect).aspect_ratio.max() < 5.0


def test_seed_reproducible_and_different():
    a = M.rectangle(W, H, h, seed=7)
    b = M.rectangle(W, H, h, seed=7)
    c = M.rectangle(W, H, h, seed=8)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.triangles, b.triangles)
    same_shape = a.points.shape == c.points.shape and a.triangles.shape == c.triangles.shape
    assert not (same_shape and np.array_equal(a.triangles, c.triangles)
                and np.allclose(a.points, c.points, atol=0.01 * h))
    # the unperturbed gmsh mesh is seed-independent and different from a seeded one
    u1, u2 = M.rectangle(W, H, h, seed=None), M.rectangle(W, H, h, seed=None)
    assert np.array_equal(u1.points, u2.points)
    assert u1.points.shape != a.points.shape or not np.allclose(u1.points, a.points)


def test_mesh_cache_serves_the_same_mesh_without_gmsh(tmp_path, monkeypatch):
    """WARPFDEM_MESH_CACHE: the first call meshes and fills the folder, a second call with the same
    arguments gives the identical mesh with gmsh unavailable, and any changed argument meshes again."""
    monkeypatch.setenv(M.MESH_CACHE_ENV, str(tmp_path))
    ref = M.rectangle(W, H, h, seed=3)
    d_ref = M.disc(0.05, 0.01, seed=3)
    assert len(list(tmp_path.glob("*.npz"))) == 2

    def no_gmsh(*a, **k):
        raise AssertionError("gmsh called although the mesh is cached")

    monkeypatch.setattr(M, "_gmsh_outline", no_gmsh)
    again, d_again = M.rectangle(W, H, h, seed=3), M.disc(0.05, 0.01, seed=3)
    assert np.array_equal(again.points, ref.points) and np.array_equal(again.triangles, ref.triangles)
    assert np.array_equal(d_again.points, d_ref.points) and np.array_equal(d_again.triangles, d_ref.triangles)
    # the cache is keyed by every argument that changes gmsh's output, to the last bit
    for call in (lambda: M.rectangle(W, H, h, seed=4), lambda: M.rectangle(W, H, h * (1 + 1e-12), seed=3),
                 lambda: M.rectangle(W * 1.5, H, h, seed=3), lambda: M.disc(0.06, 0.01, seed=3)):
        with pytest.raises(AssertionError, match="gmsh called"):
            call()
    # a damaged entry is meshed again (and replaced), not an error
    monkeypatch.undo()
    monkeypatch.setenv(M.MESH_CACHE_ENV, str(tmp_path))
    for f in tmp_path.glob("rectangle-*.npz"):
        f.write_bytes(b"not a zip file")
    fixed = M.rectangle(W, H, h, seed=3)
    assert np.array_equal(fixed.points, ref.points)
    assert not list(tmp_path.glob("*.tmp"))


def test_gmsh_state_left_alone():
    if gmsh.isInitialized():
        pytest.skip("another test left gmsh initialised")
    M.rectangle(W, H, 0.01, seed=1)
    M.disc(0.05, 0.01, seed=1)
    assert not gmsh.isInitialized()  # finalised because it was not running before
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 5)
        gmsh.model.add("users_model")
        m = M.disc(0.05, 0.01, seed=1)
        assert gmsh.isInitialized()
        assert gmsh.model.getCurrent() == "users_model"
        assert gmsh.option.getNumber("Mesh.Algorithm") == 5  # restored
        assert not any(n.startswith("warpfdem") for n in gmsh.model.list())
    finally:
        gmsh.finalize()
    # same mesh as with gmsh not running beforehand
    m2 = M.disc(0.05, 0.01, seed=1)
    assert np.array_equal(m.points, m2.points) and np.array_equal(m.triangles, m2.triangles)


D = 0.05


@pytest.fixture(scope="module")
def bd():
    return M.disc(D, 0.003, seed=0, center=(0.1, 0.2))


def test_disc_boundary_on_circle_and_area_bound(bd):
    assert_valid(bd)
    R = D / 2
    c = np.array([0.1, 0.2])
    nodes = M.boundary_nodes(bd)
    r = np.hypot(*(bd.points[nodes] - c).T)
    assert np.max(np.abs(r - R)) <= 1e-15  # on the circle to round-off (ulp(0.2) = 2.8e-17)
    # inscribed polygon through the N boundary nodes, exactly, from their angles
    N = len(nodes)
    th = np.sort(np.arctan2(*(bd.points[nodes] - c).T[::-1]))
    gaps = np.diff(np.append(th, th[0] + 2 * np.pi))
    poly_area = 0.5 * R * R * np.sin(gaps).sum()
    area = bd.signed_areas.sum()
    assert abs(area - poly_area) <= 1e-12 * poly_area
    # bounds: an inscribed N-gon has at most the regular N-gon's area; the missing
    # segments sum to <= (pi R^2 / 6) * max_gap^2
    assert area <= 0.5 * N * R * R * math.sin(2 * math.pi / N) * (1 + 1e-12)
    assert math.pi * R * R - area <= math.pi * R * R / 6 * gaps.max() ** 2
    perim = edge_lengths(bd, M.boundary_edges(bd)).sum()
    assert abs(perim - 2 * R * np.sin(gaps / 2).sum()) <= 1e-12 * perim
    assert perim <= 2 * N * R * math.sin(math.pi / N) * (1 + 1e-12) < math.pi * D


def test_disc_topology(bd):
    assert euler(bd) == 1
    assert 3 * bd.n_triangles == 2 * len(M.interior_edges(bd)) + len(M.boundary_edges(bd))


def test_generator_arguments_rejected():
    with pytest.raises(ConfigError, match="element_size"):
        M.rectangle(1, 1, 0)
    with pytest.raises(ConfigError, match="width"):
        M.rectangle(-1, 1, 0.1)
    with pytest.raises(ConfigError, match="triangles"):
        M.disc(1, 1e-5)
    with pytest.raises(ConfigError, match="pattern"):
        M.structured_rectangle(1, 1, 2, 2, pattern="diamond")
    with pytest.raises(ConfigError, match="nx"):
        M.structured_rectangle(1, 1, 0, 2)
    with pytest.raises(ConfigError, match="seed"):
        M.rectangle(1, 1, 0.5, seed=-1)
    with pytest.raises(ConfigError, match="material"):
        M.disc(1, 0.5, material=1.5)


# ------------------------------------------------------------ structured rectangles


@pytest.mark.parametrize("pattern", ["right", "alternating", "cross"])
def test_structured_counts_area(pattern):
    nx, ny, w, hh = 5, 3, 2.0, 1.5
    m = M.structured_rectangle(w, hh, nx, ny, origin=(1.0, 2.0), pattern=pattern)
    assert_valid(m)
    cells = nx * ny
    grid_edges = nx * (ny + 1) + ny * (nx + 1)
    if pattern == "cross":
        V, F, E = (nx + 1) * (ny + 1) + cells, 4 * cells, grid_edges + 4 * cells
    else:
        V, F, E = (nx + 1) * (ny + 1), 2 * cells, grid_edges + cells
    ni, nb = len(M.interior_edges(m)), len(M.boundary_edges(m))
    assert (m.n_nodes, m.n_triangles, ni + nb, nb) == (V, F, E, 2 * (nx + ny))
    assert V - E + F == 1
    assert abs(m.signed_areas.sum() - w * hh) <= REL * w * hh
    assert abs(edge_lengths(m, M.boundary_edges(m)).sum() - 2 * (w + hh)) <= REL * 7


def test_structured_patterns_differ():
    r = M.structured_rectangle(1, 1, 2, 2, pattern="right")
    a = M.structured_rectangle(1, 1, 2, 2, pattern="alternating")
    # "right": every cell has the (0,0)-(1,1) diagonal; "alternating": cell (1,0) has the other
    diag = lambda m: {tuple(sorted(e)) for t in m.triangles.tolist()
                      for e in zip(t, t[1:] + t[:1])}
    # cell (1,0) has nodes 1=(0.5,0), 2=(1,0), 4=(0.5,0.5), 5=(1,0.5)
    assert (1, 5) in diag(r) and (2, 4) not in diag(r)
    assert (2, 4) in diag(a) and (1, 5) not in diag(a)
    assert (0, 4) in diag(r) and (0, 4) in diag(a)  # cell (0,0): same diagonal


# ------------------------------------------------------------------- edge helpers


def test_edges_match_brute_force(rect):
    ref = brute_force_edges(rect)
    ie, be = M.interior_edges(rect), M.boundary_edges(rect)
    ref_int = {tuple(v[0] + v[1]) for v in ref.values() if len(v) == 2}
    ref_bnd = {v[0] for v in ref.values() if len(v) == 1}
    assert {tuple(r) for r in ie.tolist()} == ref_int
    assert {tuple(r) for r in be.tolist()} == ref_bnd
    assert np.all(ie[:, 0] < ie[:, 2])
    # consistent orientation: edge a runs p->q, edge b runs q->p
    t = rect.triangles
    pa, qa = t[ie[:, 0], ie[:, 1]], t[ie[:, 0], (ie[:, 1] + 1) % 3]
    pb, qb = t[ie[:, 2], ie[:, 3]], t[ie[:, 2], (ie[:, 3] + 1) % 3]
    assert np.array_equal(pa, qb) and np.array_equal(qa, pb)


def test_mesh_quality_closed_form():
    a = 0.3
    eq = M.TriMesh([[0, 0], [a, 0], [a / 2, a * math.sqrt(3) / 2]], [[0, 1, 2]])
    ri = M.TriMesh([[0, 0], [a, 0], [0, a]], [[0, 1, 2]])
    q = M.mesh_quality(eq)
    assert abs(q.aspect_ratio[0] - 2 / math.sqrt(3)) <= 1e-12
    assert abs(q.min_altitude[0] - a * math.sqrt(3) / 2) <= 1e-12 * a
    q = M.mesh_quality(ri)
    assert abs(q.aspect_ratio[0] - 2.0) <= 1e-12
    assert abs(q.min_altitude[0] - a / math.sqrt(2)) <= 1e-12 * a


def test_connected_components_bodies():
    a = M.structured_rectangle(1, 1, 2, 2)
    b = M.structured_rectangle(1, 1, 2, 2, origin=(1.0, 1.0))  # touches a at one corner
    m = M.TriMesh(np.vstack([b.points, a.points]),
                  np.vstack([b.triangles + 0, a.triangles + len(b.points)]))
    m, _ = M.check_and_repair(m)  # merges the shared corner node
    body = M.connected_components(m)
    assert np.array_equal(body, np.repeat([0, 1], 8))  # a node contact is not an edge


# -------------------------------------------------------------- check and repair


def base():
    return M.structured_rectangle(1.0, 1.0, 3, 3, pattern="alternating")


def test_clockwise_reoriented():
    m = base()
    t = m.triangles.copy()
    t[[1, 4]] = t[[1, 4]][:, ::-1]
    out, rep = M.check_and_repair(M.TriMesh(m.points, t))
    assert any("reoriented 2 clockwise" in r for r in rep)
    assert_valid(out)
    np.testing.assert_allclose(out.signed_areas, m.signed_areas, rtol=1e-14)


def test_duplicated_nodes_merged():
    m = base()
    n = m.n_nodes
    pts = np.vstack([m.points, m.points[:4] + 1e-9])  # copies 1e-9 m off (h ~ 0.33 m)
    t = m.triangles.copy()
    t[t < 4] += n  # half the triangles use the copies
    t[::2] = m.triangles[::2]
    out, rep = M.check_and_repair(M.TriMesh(pts, t))
    assert any("merged 4 duplicated" in r for r in rep)
    assert out.n_nodes == n
    assert len(M.interior_edges(out)) == len(M.interior_edges(m))
    assert abs(out.signed_areas.sum() - 1.0) <= 1e-8


def test_unused_nodes_dropped():
    m = base()
    pts = np.vstack([[[5.0, 5.0]], m.points, [[7.0, 7.0]]])
    out, rep = M.check_and_repair(M.TriMesh(pts, m.triangles + 1))
    assert any("dropped 2 unused" in r for r in rep)
    assert np.array_equal(out.points, m.points) and np.array_equal(out.triangles, m.triangles)


def test_valid_mesh_no_repairs():
    m = base()
    out, rep = M.check_and_repair(m)
    assert rep == [] and np.array_equal(out.triangles, m.triangles)


def raises(mesh, *words):
    with pytest.raises(MeshError) as ei:
        M.check_and_repair(mesh)
    msg = str(ei.value)
    for w in words:
        assert w in msg, msg
    return msg


def test_bad_meshes_named():
    m = base()
    p = m.points.copy()
    p[5, 1] = np.nan
    raises(M.TriMesh(p, m.triangles), "non-finite", "5")
    t = m.triangles.copy()
    t[4, 2] = 99
    raises(M.TriMesh(m.points, t), "out of range", "4", "99")
    t = m.triangles.copy()
    t[6, 2] = t[6, 0]
    raises(M.TriMesh(m.points, t), "repeated node", "6")
    raises(M.TriMesh(m.points, m.triangles[:0]), "no triangles")
    # zero area: a flat triangle glued on the top edge, collinear nodes
    pts = np.vstack([m.points, [[0.5, 1.0]]])
    t = np.vstack([m.triangles, [[12, 13, 16]]])  # nodes 12=(0,1), 13=(1/3,1)
    raises(M.TriMesh(pts, t), "zero-area", "triangle 18", "centroid (0.277778, 1)")
    # merging two nodes 1e-12 apart collapses the triangle that uses both
    pts = np.vstack([m.points, [[1.0, 1.0 + 1e-12], [1.5, 1.5]]])
    t = np.vstack([m.triangles, [[15, 17, 16]]])
    raises(M.TriMesh(pts, t), "collapses", "triangle 18")
    t = np.vstack([m.triangles, m.triangles[[3]][:, [1, 2, 0]]])
    raises(M.TriMesh(m.points, t), "duplicated triangles", "3 and 18")


def test_non_manifold_and_folded():
    pts = [[0, 0], [1, 0], [0.5, 1], [0.5, -1], [0.5, 2]]
    raises(M.TriMesh(pts, [[0, 1, 2], [1, 0, 3], [0, 1, 4]]), "non-manifold", "0-1")
    raises(M.TriMesh(pts, [[0, 1, 2], [0, 1, 4]]), "overlapping", "triangles 0 and 1")


def test_isolated_sliver_rejected_but_isolated_triangle_kept():
    m = base()
    pts = np.vstack([m.points, [[10, 0], [11, 0], [10.5, 1e-4]]])
    t = np.vstack([m.triangles, [[16, 17, 18]]])
    raises(M.TriMesh(pts, t), "sliver", "triangle 18", "1e+04")
    pts[-1] = [10.5, 0.8]
    out, _ = M.check_and_repair(M.TriMesh(pts, t))
    assert np.array_equal(M.connected_components(out), np.r_[np.zeros(18, int), 1])


# random bad input: never an exception other than MeshError; any result is valid

coord = st.integers(0, 3).map(lambda k: 0.5 * k) | st.floats(-10, 10, allow_nan=False)


@st.composite
def random_cloud(draw):
    """Random points (often on a coarse lattice: duplicates, collinear triples) and random
    triangles, sometimes glued to a valid mesh, with rare NaN / inf / bad indices."""
    n = draw(st.integers(0, 10))
    pts = np.array(draw(st.lists(st.tuples(coord, coord), min_size=n, max_size=n)),
                   dtype=float).reshape(n, 2)
    m = draw(st.integers(0, 6))
    hi = max(n - 1, 0)
    node = st.integers(0, hi)
    one = st.lists(node, min_size=3, max_size=3, unique=n >= 3) | st.tuples(node, node, node)
    tri = np.array(draw(st.lists(one, min_size=m, max_size=m)), dtype=np.int64).reshape(m, 3)
    if draw(st.booleans()):  # glue onto a valid mesh, flipping some of its triangles
        g = M.structured_rectangle(1.5, 1.5, 3, 3, pattern=draw(st.sampled_from(["right", "cross"])))
        gt = g.triangles.copy()
        flip = np.array(draw(st.lists(st.booleans(), min_size=len(gt), max_size=len(gt))))
        gt[flip] = gt[flip][:, ::-1]
        tri = np.vstack([gt, tri + len(g.points)])
        pts = np.vstack([g.points, pts])
    corrupt = draw(st.sampled_from(["none"] * 6 + ["nan", "inf", "index", "negative"]))
    if corrupt in ("nan", "inf") and len(pts):
        pts[draw(st.integers(0, len(pts) - 1)), draw(st.integers(0, 1))] = (
            np.nan if corrupt == "nan" else -np.inf)
    elif corrupt in ("index", "negative") and len(tri):
        tri[draw(st.integers(0, len(tri) - 1)), draw(st.integers(0, 2))] = (
            len(pts) if corrupt == "index" else -1)
    return pts, tri


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_cloud())
def test_random_clouds_repair_or_mesherror(data):
    pts, tri = data
    try:
        out, _ = M.check_and_repair(M.TriMesh(pts, tri))
    except MeshError as e:
        assert str(e)
        return
    assert_valid(out)
    assert out.n_triangles == len(tri)
    M.interior_edges(out)  # topology helpers accept every repaired mesh


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans(), st.booleans(), st.booleans())
def test_corrupted_valid_mesh_is_repaired(seed, flip, dup, nan):
    """flipped triangles, duplicated nodes and permuted numbering are repaired back to
    the same geometry; an injected NaN is always a MeshError."""
    rng = np.random.default_rng(seed)
    ref = M.structured_rectangle(2.0, 1.0, 4, 3, pattern=["right", "alternating", "cross"][seed % 3])
    pts, tri = ref.points.copy(), ref.triangles.copy()
    if flip:
        k = rng.random(len(tri)) < 0.5
        tri[k] = tri[k][:, ::-1]
    if dup:
        copy = rng.choice(len(pts), size=5, replace=False)
        pts = np.vstack([pts, pts[copy] + rng.uniform(-1e-9, 1e-9, (5, 2))])
        for c, new in zip(copy, range(len(ref.points), len(pts))):
            use = (tri == c) & (rng.random(tri.shape) < 0.5)
            tri[use] = new
    perm = rng.permutation(len(pts))
    inv = np.argsort(perm)
    pts, tri = pts[perm], inv[tri]
    if nan:
        pts[rng.integers(len(pts))] = [np.nan, 0.0]
        with pytest.raises(MeshError, match="non-finite"):
            M.check_and_repair(M.TriMesh(pts, tri))
        return
    out, rep = M.check_and_repair(M.TriMesh(pts, tri))
    assert_valid(out)
    assert out.n_nodes == ref.n_nodes
    np.testing.assert_allclose(np.abs(out.signed_areas), np.abs(ref.signed_areas), rtol=1e-7)
    assert len(M.interior_edges(out)) == len(M.interior_edges(ref))
    assert euler(out) == 1


# -------------------------------------------------------------------------- load


@pytest.fixture(scope="module")
def gmsh_files(tmp_path_factory):
    """Two adjacent unit squares (physical 5 and 9, conforming) plus a separate square
    (physical 9), written by gmsh in msh 4.1 and 2.2, and converted to vtu by meshio."""
    d = tmp_path_factory.mktemp("gmsh")
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("fixture")
        g = gmsh.model.geo
        lc = 0.3
        P = {xy: g.addPoint(xy[0] * 0.01, xy[1] * 0.01, 0, lc * 0.01) for xy in
             [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1), (3, 0), (4, 0), (3, 1), (4, 1)]}
        L = lambda a, b: g.addLine(P[a], P[b])
        mid = L((1, 0), (1, 1))
        sA = g.addPlaneSurface([g.addCurveLoop([L((0, 0), (1, 0)), mid, L((1, 1), (0, 1)),
                                                L((0, 1), (0, 0))])])
        bottom = L((1, 0), (2, 0))
        sB = g.addPlaneSurface([g.addCurveLoop([bottom, L((2, 0), (2, 1)), L((2, 1), (1, 1)),
                                                -mid])])
        sC = g.addPlaneSurface([g.addCurveLoop([L((3, 0), (4, 0)), L((4, 0), (4, 1)),
                                                L((4, 1), (3, 1)), L((3, 1), (3, 0))])])
        g.synchronize()
        gmsh.model.addPhysicalGroup(2, [sA], 5)
        gmsh.model.addPhysicalGroup(2, [sB, sC], 9)
        gmsh.model.addPhysicalGroup(1, [bottom], 1)  # line cells: must be ignored
        gmsh.model.mesh.generate(2)
        files = {}
        for v in (4.1, 2.2):
            gmsh.option.setNumber("Mesh.MshFileVersion", v)
            files[v] = d / f"two_materials_v{v}.msh"
            gmsh.write(str(files[v]))
    finally:
        gmsh.finalize()
    files["vtu"] = d / "two_materials.vtu"
    meshio.read(files[4.1]).write(files["vtu"])
    return files


@pytest.mark.parametrize("fmt", [4.1, 2.2, "vtu"])
def test_load_physical_groups(gmsh_files, fmt):
    m = M.load(gmsh_files[fmt])
    assert_valid(m)
    c = m.centroids / 0.01
    u = 1e-4  # one square, m^2
    assert set(np.unique(m.material)) == {0, 1}
    assert np.all(m.material[c[:, 0] < 1] == 0) and np.all(m.material[c[:, 0] > 1] == 1)
    a = m.signed_areas
    assert abs(a[m.material == 0].sum() - u) <= REL * u
    assert abs(a[m.material == 1].sum() - 2 * u) <= REL * 2 * u
    assert np.all(m.body[c[:, 0] < 2] == 0) and np.all(m.body[c[:, 0] > 3] == 1)
    assert euler(m) == 2  # two simply connected bodies
    m2 = M.load(gmsh_files[fmt], material_tags={5: 3, 9: 7})
    assert np.array_equal(m2.material, np.where(m.material == 0, 3, 7))
    with pytest.raises(MeshError, match=r"tag\(s\) \[9\]"):
        M.load(gmsh_files[fmt], material_tags={5: 0})


def test_to_meshio_round_trip(tmp_path):
    m = M.structured_rectangle(0.02, 0.01, 4, 2, material=0)
    m.material[:] = np.where(m.centroids[:, 0] < 0.01, 2, 4)
    mm = M.to_meshio(m)
    assert mm.points.shape == (m.n_nodes, 3) and np.all(mm.points[:, 2] == 0)
    for ext in ("vtu", "vtk", "xdmf"):
        f = tmp_path / f"m.{ext}"
        mm.write(f)
        back = M.load(f)
        assert np.array_equal(back.points, m.points)
        assert np.array_equal(back.triangles, m.triangles)
        assert np.array_equal(back.material, m.material)  # "material" ids kept as they are
        assert np.all(back.body == 0)


def write(tmp_path, name, points, cells, **kw):
    f = tmp_path / name
    meshio.Mesh(points, cells, **kw).write(f)
    return f


def load_error(path, *words):
    with pytest.raises(MeshError) as ei:
        M.load(path)
    msg = str(ei.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_load_bad_files(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [.5, 0, 0], [.5, .5, 0]], float)
    load_error(tmp_path / "nothing.msh", "nothing.msh", "does not exist")
    junk = tmp_path / "junk.msh"
    junk.write_text("this is not a mesh\n$Nodes\n1 2 3\n")
    load_error(junk, "junk.msh", "cannot read")
    other = tmp_path / "cloud.xyz123"
    other.write_text("1 2 3\n")
    load_error(other, "cloud.xyz123", "cannot read")
    load_error(write(tmp_path, "t6.vtu", pts, [("triangle6", [[0, 1, 2, 4, 5, 3]])]),
               "triangle6", "3-node")
    load_error(write(tmp_path, "lines.vtu", pts, [("line", [[0, 1], [1, 2]])]),
               "no triangle cells", "line")
    load_error(write(tmp_path, "quad.vtu", pts, [("triangle", [[0, 1, 2]]),
                                                  ("quad", [[0, 1, 3, 2]])]), "quad")
    bent = pts.copy()
    bent[3, 2] = 0.5
    load_error(write(tmp_path, "bent.vtu", bent, [("triangle", [[0, 1, 3], [0, 3, 2]])]),
               "not planar")
    load_error(write(tmp_path, "flat.vtu", pts, [("triangle", [[0, 1, 4]])]), "zero-area")


def test_load_untagged_and_repairs(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [9, 9, 0]], float)
    f = write(tmp_path, "cw.vtu", pts, [("vertex", [[4]]), ("triangle", [[0, 2, 1], [1, 3, 2]])])
    m, rep = M.load(f, return_repairs=True)
    assert np.all(m.material == 0) and np.all(m.body == 0)
    assert_valid(m)
    assert m.n_nodes == 4 and abs(m.signed_areas.sum() - 1.0) <= REL
    assert any("reoriented 1" in r for r in rep) and any("dropped 1 unused" in r for r in rep)


@pytest.mark.parametrize("n_rings", [1, 3, 12])
def test_ring_disc_tiles_the_inscribed_polygon(n_rings):
    # 6 n^2 counter-clockwise triangles that tile the regular 6n-gon of radius R exactly:
    # area 1/2 (6 n) R^2 sin(2 pi / 6n), boundary = its 6n edges, a conforming mesh
    R = 0.025
    m = M.ring_disc(2 * R, n_rings, center=(0.1, -0.2))
    k = 6 * n_rings
    assert m.n_triangles == 6 * n_rings ** 2 and m.n_nodes == 1 + 3 * n_rings * (n_rings + 1)
    assert (m.signed_areas > 0).all()
    assert abs(m.signed_areas.sum() - 0.5 * k * R ** 2 * np.sin(2 * np.pi / k)) < 1e-12 * R ** 2
    assert len(M.boundary_edges(m)) == k
    r = np.linalg.norm(m.points - (0.1, -0.2), axis=1)
    assert r.max() == pytest.approx(R, rel=1e-12)
    assert M.mesh_quality(m).aspect_ratio.max() < 4.0
