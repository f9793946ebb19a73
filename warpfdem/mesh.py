"""Triangle meshes: the container, gmsh specimen generators, meshio loading, checks.

A `TriMesh` is the input of `ModelBuilder.add_mesh`: conforming (shared-node)
triangles, counter-clockwise, with a material id and a body id per triangle.

Public functions
----------------
rectangle(width, height, element_size, seed=0, origin, material, body)
    unstructured gmsh (Frontal-Delaunay) mesh of a rectangle (UCS / biaxial specimen).
disc(diameter, element_size, seed=0, center, material, body)
    unstructured gmsh mesh of a disc (Brazilian disc specimen).
structured_rectangle(width, height, nx, ny, origin, pattern, material, body)
    pure-numpy structured triangulation ("right", "alternating", "cross").
load(path, material_tags=None)
    any file meshio reads; 3-node triangles only.
check_and_repair(mesh, tol) -> (mesh, repairs)
    validity checks; repairs what can be repaired unambiguously.
mesh_quality(mesh) -> MeshQuality(aspect_ratio, min_altitude)
interior_edges(mesh), boundary_edges(mesh), boundary_nodes(mesh), connected_components(mesh)
    vectorised edge topology (sort + run detection, O(m log m)).
to_meshio(mesh) -> meshio.Mesh

Conventions: local edge e of a triangle runs from local node e to local node
(e + 1) % 3. Every generator and `load` passes its result through
`check_and_repair`, so what they return is valid by construction.
"""
from __future__ import annotations

import contextlib
import io
import itertools
import logging
import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .errors import ConfigError, MeshError

log = logging.getLogger(__name__)

#: default relative tolerance of `check_and_repair` (times a typical edge length h):
#: nodes closer than tol*h are merged, triangles with |area| < tol*h^2 are degenerate.
DEFAULT_TOL = 1e-6
#: an edge-isolated triangle whose aspect ratio (longest edge / smallest altitude)
#: exceeds this is rejected as a "disconnected sliver".
MAX_ISOLATED_ASPECT = 1e3
#: refuse to generate meshes bigger than this many (estimated) triangles.
MAX_GENERATED_TRIANGLES = 20_000_000
#: amplitude of the seeded interior-node perturbation, as a fraction of element_size.
PERTURBATION = 0.15
#: relative amplitude of the seeded mesh-size modulation given to gmsh.
SIZE_MODULATION = 0.05


@dataclass
class TriMesh:
    """A conforming 2-D triangle mesh.

    points: node coordinates [m], shape (n, 2), float64
    triangles: node indices, shape (m, 3), int64, counter-clockwise
    material: material id per triangle, shape (m,), int64 (default 0)
    body: body id per triangle, shape (m,), int64 (default 0)
    """

    points: np.ndarray
    triangles: np.ndarray
    material: np.ndarray = field(default=None)
    body: np.ndarray = field(default=None)

    def __post_init__(self):
        self.points = np.ascontiguousarray(np.asarray(self.points, dtype=np.float64)[:, :2])
        self.triangles = np.ascontiguousarray(np.asarray(self.triangles, dtype=np.int64))
        m = len(self.triangles)
        if self.material is None:
            self.material = np.zeros(m, dtype=np.int64)
        if self.body is None:
            self.body = np.zeros(m, dtype=np.int64)
        self.material = np.asarray(self.material, dtype=np.int64).reshape(-1)
        self.body = np.asarray(self.body, dtype=np.int64).reshape(-1)
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise MeshError(f"triangles must have shape (m, 3), got {self.triangles.shape}")
        if len(self.material) != m or len(self.body) != m:
            raise MeshError("material and body need one entry per triangle")

    @property
    def signed_areas(self) -> np.ndarray:
        """Signed area of each triangle [m^2] (positive when counter-clockwise)."""
        p = self.points[self.triangles]
        a = p[:, 1] - p[:, 0]
        b = p[:, 2] - p[:, 0]
        return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])

    @property
    def n_nodes(self) -> int:
        return len(self.points)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def centroids(self) -> np.ndarray:
        """Centroid of each triangle [m], shape (m, 2)."""
        return self.points[self.triangles].mean(axis=1)


# --------------------------------------------------------------------------- helpers


def _examples(idx, k=5) -> str:
    idx = np.asarray(idx).reshape(-1)
    s = ", ".join(str(int(i)) for i in idx[:k])
    return s + (", ..." if len(idx) > k else "")


def _xy(p) -> str:
    return f"({p[0]:.6g}, {p[1]:.6g})"


def _edge_nodes(triangles: np.ndarray):
    """Directed edges (start, end) in the order 3*t + e (edge e of triangle t)."""
    a = triangles.reshape(-1)
    b = triangles[:, [1, 2, 0]].reshape(-1)
    return a, b


def _edge_groups(triangles: np.ndarray, n_nodes: int):
    """Group the 3m directed edges by their undirected node pair.

    Returns (a, b, order, starts, counts): edge ids `order[starts[k]:starts[k]+counts[k]]`
    share one node pair. O(m log m), no Python loop over triangles.
    """
    a, b = _edge_nodes(triangles)
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    key = lo * np.int64(max(n_nodes, 1)) + hi
    order = np.argsort(key)
    ks = key[order]
    new = np.empty(len(ks), dtype=bool)
    if len(ks):
        new[0] = True
        new[1:] = ks[1:] != ks[:-1]
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(ks)))
    return a, b, order, starts, counts


def _raise_non_manifold(points, a, b, order, starts, counts):
    bad = np.flatnonzero(counts > 2)
    k = bad[0]
    edges = order[starts[k]:starts[k] + counts[k]]
    p, q = int(a[edges[0]]), int(b[edges[0]])
    raise MeshError(
        f"non-manifold mesh: {len(bad)} edge(s) are shared by more than 2 triangles; "
        f"e.g. edge of nodes {p}-{q} from {_xy(points[p])} to {_xy(points[q])} is shared by "
        f"triangles {_examples(edges // 3, 8)}")


def _pairs(mesh: TriMesh, check: bool = True):
    a, b, order, starts, counts = _edge_groups(mesh.triangles, len(mesh.points))
    if check and np.any(counts > 2):
        _raise_non_manifold(mesh.points, a, b, order, starts, counts)
    s2 = starts[counts == 2]
    e1 = order[s2]
    e2 = order[s2 + 1]
    ea = np.minimum(e1, e2)
    eb = np.maximum(e1, e2)
    eb_only = order[starts[counts == 1]]
    return a, b, ea, eb, np.sort(eb_only)


def spatial_order(mesh: TriMesh, bits: int = 16) -> np.ndarray:
    """Permutation of the triangles along a Morton (Z-order) curve of their centroids.

    Neighbouring triangles then sit close in memory, so the kernels that read a triangle
    and its neighbours (joints, contact) touch few cache lines; mesh generators number
    triangles in front or row order, which puts a triangle's neighbours up to a front
    (or a whole mesh, for split cells) away.
    """
    c = mesh.centroids
    if len(c) == 0:
        return np.zeros(0, np.int64)
    lo, span = c.min(0), np.ptp(c, axis=0).max()
    q = ((c - lo) / (span if span > 0 else 1.0) * ((1 << bits) - 1)).astype(np.uint64)
    code = np.zeros(len(c), np.uint64)
    for b in range(bits):  # interleave the bits of x (even) and y (odd)
        code |= ((q[:, 0] >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b)
        code |= ((q[:, 1] >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b + 1)
    return np.argsort(code, kind="stable")


def reorder_triangles(mesh: TriMesh, order: np.ndarray) -> TriMesh:
    """The mesh with its triangles (and their material and body ids) in the given order."""
    return TriMesh(mesh.points, mesh.triangles[order], mesh.material[order], mesh.body[order])


def interior_edges(mesh: TriMesh) -> np.ndarray:
    """Edges shared by two triangles, shape (k, 4) int64: (tri_a, local_a, tri_b, local_b).

    tri_a < tri_b; rows are ordered by the (sorted) node pair of the edge. In a
    consistently oriented mesh edge local_a of tri_a runs opposite to edge local_b of
    tri_b. Raises MeshError for an edge shared by more than two triangles.
    """
    _, _, ea, eb, _ = _pairs(mesh)
    return np.stack([ea // 3, ea % 3, eb // 3, eb % 3], axis=1).astype(np.int64)


def boundary_edges(mesh: TriMesh) -> np.ndarray:
    """Edges that belong to a single triangle, shape (k, 2) int64: (tri, local_edge).

    Sorted by triangle, then local edge. Raises MeshError on non-manifold edges.
    """
    _, _, _, _, e = _pairs(mesh)
    return np.stack([e // 3, e % 3], axis=1).astype(np.int64)


def boundary_nodes(mesh: TriMesh) -> np.ndarray:
    """Sorted indices of the nodes on the boundary (each is the first node of a boundary edge)."""
    b = boundary_edges(mesh)
    return np.unique(mesh.triangles[b[:, 0], b[:, 1]])


def _union_find(n: int, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """Vectorised union-find; returns for each item the smallest index of its component."""
    parent = np.arange(n, dtype=np.int64)
    ia = np.asarray(ia, dtype=np.int64)
    ib = np.asarray(ib, dtype=np.int64)
    while len(ia):
        pa = parent[ia]
        pb = parent[ib]
        diff = pa != pb
        if not diff.any():
            break
        pa, pb = pa[diff], pb[diff]
        ia, ib = ia[diff], ib[diff]
        # roots only (parent is fully compressed): hook the larger root onto the smaller
        np.minimum.at(parent, np.maximum(pa, pb), np.minimum(pa, pb))
        while True:
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
    return parent


def connected_components(mesh: TriMesh) -> np.ndarray:
    """Body id per triangle: edge-connected components numbered 0.. in order of their
    lowest triangle index (triangles touching at a single node are separate bodies)."""
    _, _, ea, eb, _ = _pairs(mesh)
    root = _union_find(len(mesh.triangles), ea // 3, eb // 3)
    _, labels = np.unique(root, return_inverse=True)
    return labels.astype(np.int64)


class MeshQuality(NamedTuple):
    """Per-triangle quality.

    aspect_ratio: longest edge / smallest altitude = L_max^2 / (2 |A|); 2/sqrt(3) ~ 1.155
        for an equilateral triangle, inf for a degenerate one.
    min_altitude: smallest altitude 2 |A| / L_max [m] (what limits the stable time step).
    """

    aspect_ratio: np.ndarray
    min_altitude: np.ndarray


def mesh_quality(mesh: TriMesh) -> MeshQuality:
    """Aspect ratio L_max^2/(2|A|) and smallest altitude 2|A|/L_max of every triangle."""
    p = mesh.points[mesh.triangles]
    d = p[:, [1, 2, 0]] - p
    l2 = np.einsum("mij,mij->mi", d, d).max(axis=1)
    area2 = np.abs(2.0 * mesh.signed_areas)
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = np.where(area2 > 0, l2 / area2, np.inf)
        lmax = np.sqrt(l2)
        alt = np.where(lmax > 0, area2 / lmax, 0.0)
    return MeshQuality(aspect, alt)


# ------------------------------------------------------------------ check and repair


def _duplicate_pairs(points: np.ndarray, eps: float):
    """Pairs (i, j) of nodes within eps of each other (hashed grid of cell 2*eps; four
    half-shifted grids so that every pair closer than eps shares a cell in one of them)."""
    n = len(points)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    c = 2.0 * eps
    rel = (points - points.min(axis=0)) / c
    out_i, out_j = [], []
    for sx, sy in itertools.product((0.0, 0.5), repeat=2):
        ix = np.floor(rel[:, 0] + sx).astype(np.int64)
        iy = np.floor(rel[:, 1] + sy).astype(np.int64)
        order = np.lexsort((iy, ix))
        same = (ix[order][1:] == ix[order][:-1]) & (iy[order][1:] == iy[order][:-1])
        k = np.flatnonzero(same)
        if len(k) == 0:
            continue
        i, j = order[k], order[k + 1]
        close = np.hypot(*(points[i] - points[j]).T) <= eps
        out_i.append(i[close])
        out_j.append(j[close])
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_i), np.concatenate(out_j)


def check_and_repair(mesh: TriMesh, tol: float = DEFAULT_TOL,
                     max_isolated_aspect: float = MAX_ISOLATED_ASPECT):
    """Check a mesh and repair what is unambiguous. Returns (new_mesh, repairs).

    h is the median edge length. In this order:
      * points not (n, 2), no triangles, non-finite coordinates        -> MeshError
      * node index out of range, a node repeated in one triangle      -> MeshError
      * nodes coincident within tol*h: merged into the lowest index   (repair); a
        triangle that collapses by the merge                          -> MeshError
      * |area| < tol*h^2 (zero-area triangle)                         -> MeshError
      * clockwise triangles: reoriented by swapping nodes 1 and 2     (repair)
      * unused nodes: dropped, nodes renumbered compactly             (repair)
      * duplicated triangles (same node set)                          -> MeshError
      * an edge shared by more than two triangles (non-manifold)      -> MeshError
      * two triangles on the same side of their shared edge (folded /
        overlapping, detected as equal edge direction after reorienting) -> MeshError
      * an edge-isolated triangle (no neighbour through an edge) with aspect ratio
        (longest edge / smallest altitude) > max_isolated_aspect       -> MeshError
    Material and body ids are carried over unchanged (no triangle is dropped or
    reordered). Overlaps of triangles that share no edge are not detected.
    `repairs` lists one human-readable line per repair made (empty if none).
    """
    if not (np.isfinite(tol) and tol > 0):
        raise ConfigError(f"check_and_repair: tol must be a positive number, got {tol!r}")
    points = np.asarray(mesh.points, dtype=np.float64)
    tri = np.array(mesh.triangles, dtype=np.int64)
    repairs: list[str] = []
    if points.ndim != 2 or points.shape[1] != 2:
        raise MeshError(f"points must have shape (n, 2), got {points.shape}")
    if len(tri) == 0:
        raise MeshError("mesh has no triangles")
    n = len(points)
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if len(bad):
        raise MeshError(f"non-finite node coordinates at {len(bad)} node(s): "
                        f"{_examples(bad)} (first: {points[bad[0]].tolist()})")
    bad = np.flatnonzero(((tri < 0) | (tri >= n)).any(axis=1))
    if len(bad):
        raise MeshError(f"node index out of range [0, {n}) in {len(bad)} triangle(s): "
                        f"{_examples(bad)} (triangle {bad[0]} = {tri[bad[0]].tolist()})")
    rep = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 2] == tri[:, 0])
    bad = np.flatnonzero(rep)
    if len(bad):
        raise MeshError(f"repeated node within a triangle in {len(bad)} triangle(s): "
                        f"{_examples(bad)} (triangle {bad[0]} = {tri[bad[0]].tolist()})")

    with np.errstate(all="ignore"):
        a, b = _edge_nodes(tri)
        lengths = np.hypot(*(points[b] - points[a]).T)
        h = float(np.median(lengths))
        if not np.isfinite(h) or not np.all(np.isfinite(lengths)):
            raise MeshError("node coordinates too large: edge lengths overflow")
        if h <= 0:
            h = float(lengths.max())
        if h <= 0:
            raise MeshError("every triangle edge has zero length (all nodes coincide)")
        extent = float(np.ptp(points, axis=0).max())
        eps = max(tol * h, 1e-12 * extent, np.finfo(float).tiny)

    # coincident nodes -> merge into the lowest index
    i, j = _duplicate_pairs(points, eps)
    if len(i):
        root = _union_find(n, i, j)
        dup = np.flatnonzero(root != np.arange(n))
        new_tri = root[tri]
        rep = ((new_tri[:, 0] == new_tri[:, 1]) | (new_tri[:, 1] == new_tri[:, 2])
               | (new_tri[:, 2] == new_tri[:, 0]))
        badt = np.flatnonzero(rep)
        if len(badt):
            t = badt[0]
            raise MeshError(
                f"degenerate triangle(s) {_examples(badt)}: triangle {t} with nodes "
                f"{tri[t].tolist()} at centroid {_xy(points[tri[t]].mean(axis=0))} collapses "
                f"when nodes coincident within {eps:.3g} m are merged")
        if np.any(new_tri != tri):
            repairs.append(
                f"merged {len(dup)} duplicated node(s) coincident within {eps:.3g} m into "
                f"their lowest-index copy (e.g. node {dup[0]} -> {root[dup[0]]} at "
                f"{_xy(points[dup[0]])})")
        tri = new_tri

    area = TriMesh(points, tri).signed_areas
    bad = np.flatnonzero(np.abs(area) < tol * h * h)
    if len(bad):
        t = bad[0]
        raise MeshError(
            f"zero-area triangle(s) (|area| < {tol:g} h^2, h = {h:.3g} m): {len(bad)} "
            f"triangle(s) {_examples(bad)}; triangle {t} has area {area[t]:.3g} m^2 at "
            f"centroid {_xy(points[tri[t]].mean(axis=0))}")
    cw = np.flatnonzero(area < 0)
    if len(cw):
        tri[cw] = tri[cw][:, [0, 2, 1]]
        repairs.append(f"reoriented {len(cw)} clockwise triangle(s) to counter-clockwise "
                       f"(swapped local nodes 1 and 2): {_examples(cw)}")

    used = np.zeros(n, dtype=bool)
    used[tri.reshape(-1)] = True
    if not used.all():
        unused = np.flatnonzero(~used)
        newidx = np.cumsum(used) - 1
        tri = newidx[tri]
        points = points[used]
        repairs.append(f"dropped {len(unused)} unused node(s) and renumbered the rest: "
                       f"{_examples(unused)}")
    n = len(points)

    st = np.sort(tri, axis=1)
    order = np.lexsort((st[:, 2], st[:, 1], st[:, 0]))
    s = st[order]
    same = np.flatnonzero((s[1:] == s[:-1]).all(axis=1))
    if len(same):
        t1, t2 = sorted((int(order[same[0]]), int(order[same[0] + 1])))
        raise MeshError(
            f"duplicated triangles (same node set): {len(same)} duplicate(s); e.g. triangles "
            f"{t1} and {t2} with nodes {tri[t1].tolist()} at centroid "
            f"{_xy(points[tri[t1]].mean(axis=0))}")

    out = TriMesh(points, tri, mesh.material.copy(), mesh.body.copy())
    a, b, ea, eb, _ = _pairs(out)
    fold = np.flatnonzero(a[ea] == a[eb])
    if len(fold):
        e1, e2 = ea[fold[0]], eb[fold[0]]
        p, q = int(a[e1]), int(b[e1])
        raise MeshError(
            f"overlapping (folded) triangles: {len(fold)} edge(s) have both triangles on the "
            f"same side; e.g. triangles {e1 // 3} and {e2 // 3} on edge {p}-{q} from "
            f"{_xy(points[p])} to {_xy(points[q])}")

    has_nb = np.zeros(len(tri), dtype=bool)
    has_nb[ea // 3] = True
    has_nb[eb // 3] = True
    iso = np.flatnonzero(~has_nb)
    if len(iso):
        asp = mesh_quality(TriMesh(points, tri[iso])).aspect_ratio
        bad = iso[asp > max_isolated_aspect]
        if len(bad):
            t = bad[0]
            raise MeshError(
                f"disconnected sliver triangle(s) {_examples(bad)}: triangle {t} shares no "
                f"edge with any other triangle and has aspect ratio "
                f"{asp[asp > max_isolated_aspect][0]:.3g} > {max_isolated_aspect:g} at "
                f"centroid {_xy(points[tri[t]].mean(axis=0))}")
    for r in repairs:
        log.info("mesh repair: %s", r)
    return out, repairs


# ------------------------------------------------------------------------ generators


def _positive(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
    return v


def _point2(name, value):
    try:
        p = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a pair (x, y), got {value!r}") from None
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ConfigError(f"{name} must be a finite pair (x, y), got {value!r}")
    return float(p[0]), float(p[1])


def _int_arg(name, value, allow_none=False, minimum=None):
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _check_size(what, area, h):
    est = 2.31 * area / (h * h)
    if est > MAX_GENERATED_TRIANGLES:
        raise ConfigError(f"{what}: element_size {h:g} m would give ~{est:.3g} triangles "
                          f"(limit {MAX_GENERATED_TRIANGLES:g}); use a larger element_size")


# options forced for every generated mesh (restored afterwards if gmsh was already up)
_GMSH_OPTIONS = {
    "General.Terminal": 0,
    "General.Verbosity": 0,
    "Mesh.Algorithm": 6,  # Frontal-Delaunay
    "Mesh.ElementOrder": 1,
    "Mesh.RecombineAll": 0,
    "Mesh.SubdivisionAlgorithm": 0,
    "Mesh.MeshSizeFactor": 1.0,
    "Mesh.MeshSizeMin": 0.0,
    "Mesh.MeshSizeMax": 1e22,
    "Mesh.MeshSizeFromPoints": 0,
    "Mesh.MeshSizeFromCurvature": 0,
    "Mesh.MeshSizeExtendFromBoundary": 0,
    "Mesh.MaxNumThreads2D": 1,
}
_model_counter = itertools.count()


@contextlib.contextmanager
def _gmsh_model(name):
    """A fresh gmsh model; gmsh is initialised only if it was not, and finalised then.
    If the caller already had gmsh running its current model and options are restored."""
    import gmsh

    was_up = bool(gmsh.isInitialized())
    saved = {}
    prev_model = None
    if not was_up:
        gmsh.initialize(readConfigFiles=False, interruptible=False)
    else:
        try:
            prev_model = gmsh.model.getCurrent()
        except Exception:
            prev_model = None
        for k in _GMSH_OPTIONS:
            try:
                saved[k] = gmsh.option.getNumber(k)
            except Exception:
                pass
    model = f"warpfdem_{name}_{next(_model_counter)}"
    try:
        for k, v in _GMSH_OPTIONS.items():
            gmsh.option.setNumber(k, v)
        gmsh.model.add(model)
        yield gmsh
    finally:
        if not was_up:
            gmsh.finalize()
        else:
            try:
                gmsh.model.setCurrent(model)
                gmsh.model.remove()
                if prev_model:
                    gmsh.model.setCurrent(prev_model)
            finally:
                for k, v in saved.items():
                    gmsh.option.setNumber(k, v)


def _size_field(gmsh, h, seed):
    """Background mesh size: h, modulated by +-SIZE_MODULATION*h with two seeded plane
    waves (wavelengths 4..12 h) so that different seeds give different connectivity."""
    if seed is None:
        formula = f"{h:.17e}"
    else:
        rng = np.random.default_rng([int(seed), 0x5EED])
        terms = []
        for _ in range(2):
            k = 2 * np.pi / (h * rng.uniform(4.0, 12.0))
            th, ph = rng.uniform(0.0, 2 * np.pi, size=2)
            terms.append(f"Sin(({k * np.cos(th):.12e})*x+({k * np.sin(th):.12e})*y"
                         f"+({ph:.12e}))")
        formula = f"{h:.17e}*(1+{SIZE_MODULATION / 2:.6e}*({'+'.join(terms)}))"
    f = gmsh.model.mesh.field.add("MathEval")
    gmsh.model.mesh.field.setString(f, "F", formula)
    gmsh.model.mesh.field.setAsBackgroundMesh(f)


def _extract(gmsh, what):
    tags, coords, _ = gmsh.model.mesh.getNodes()
    tags = np.asarray(tags, dtype=np.int64)
    pts = np.asarray(coords, dtype=np.float64).reshape(-1, 3)[:, :2]
    etypes = gmsh.model.mesh.getElementTypes(2)
    if list(etypes) != [2]:
        raise MeshError(f"gmsh produced element types {list(etypes)} for {what}, "
                        f"expected only 3-node triangles (type 2)")
    _, enodes = gmsh.model.mesh.getElementsByType(2)
    enodes = np.asarray(enodes, dtype=np.int64).reshape(-1, 3)
    order = np.argsort(tags)
    tri = order[np.searchsorted(tags[order], enodes)]
    return pts, tri


def _perturb(mesh: TriMesh, amplitude: float, rng) -> TriMesh:
    """Move interior nodes by a seeded random vector of length <= amplitude (uniform in
    a disc). A move is halved (up to 12 times, then dropped) for every node of a
    triangle that would lose more than half of its smallest altitude, so no triangle
    inverts and quality stays bounded. Boundary nodes do not move."""
    pts0 = mesh.points
    tri = mesh.triangles
    bnd = boundary_edges(mesh)
    fixed = np.zeros(len(pts0), dtype=bool)
    bt = tri[bnd[:, 0]]
    fixed[bt[np.arange(len(bnd)), bnd[:, 1]]] = True
    fixed[bt[np.arange(len(bnd)), (bnd[:, 1] + 1) % 3]] = True
    r = amplitude * np.sqrt(rng.uniform(0.0, 1.0, len(pts0)))
    th = rng.uniform(0.0, 2 * np.pi, len(pts0))
    d = np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
    d[fixed] = 0.0
    alt0 = mesh_quality(mesh).min_altitude
    for it in range(13):
        trial = TriMesh(pts0 + d, tri)
        bad = (trial.signed_areas <= 0) | (mesh_quality(trial).min_altitude < 0.5 * alt0)
        if not bad.any():
            return trial
        nodes = np.unique(tri[bad])
        d[nodes] *= 0.0 if it == 11 else 0.5
    return TriMesh(pts0 + d, tri)  # not reached: zero displacement restores the mesh


def _finish(pts, tri, material, body):
    m, _ = check_and_repair(TriMesh(pts, tri))
    m.material[:] = material
    m.body[:] = body
    return m


#: environment variable naming a folder where the gmsh output of the generators is kept (see `_mesh_outline`)
MESH_CACHE_ENV = "WARPFDEM_MESH_CACHE"
#: bump when the generators' gmsh input (options, size field, outline) changes, so old entries are not reused
_CACHE_FORMAT = 1


def _cache_path(name, key):
    """The cache file of one generator call, or None when WARPFDEM_MESH_CACHE is unset."""
    folder = os.environ.get(MESH_CACHE_ENV)
    if not folder:
        return None
    import hashlib
    import json

    # repr keeps every float bit: two element sizes that print alike are still two entries
    text = json.dumps({"format": _CACHE_FORMAT, "generator": name, "size_modulation": repr(SIZE_MODULATION),
                       "options": sorted(_GMSH_OPTIONS.items()), **{k: repr(v) for k, v in key.items()}},
                      sort_keys=True)
    return os.path.join(folder, f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:20]}.npz")


def _cache_read(path):
    try:
        with np.load(path) as z:
            return z["points"].copy(), z["triangles"].copy()
    except FileNotFoundError:
        return None
    except Exception as exc:  # a damaged or foreign entry: mesh again and replace it
        log.warning("mesh cache entry %s unreadable (%s): meshing again", path, exc)
        return None


def _cache_write(path, pts, tri):
    try:
        import gmsh

        version = gmsh.__version__
    except Exception:
        version = "unknown"
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(tmp, "wb") as f:
            np.savez(f, points=pts, triangles=tri, gmsh_version=np.array(version))
        os.replace(tmp, path)  # atomic: a reader sees the old entry or the whole new one
    except OSError as exc:  # a cache that cannot be written costs time, never the mesh
        log.warning("mesh cache %s not written: %s", path, exc)
        with contextlib.suppress(OSError):
            os.remove(tmp)


def _mesh_outline(name, what, outline, h, seed, key):
    """Mesh the plane surface bounded by the curves outline(gmsh.model.geo) returns; (points, triangles).

    With WARPFDEM_MESH_CACHE set to a folder, gmsh's output is kept there under a hash of the
    generator, its exact arguments (`key`), the size-field modulation and the gmsh options, and
    read back instead of meshing again: a calibration or sweep meshes each specimen once, and a
    host without gmsh (a GPU node) runs from a folder filled elsewhere. The deterministic numpy
    steps after gmsh (snapping, repair, the seeded perturbation) run on every call."""
    path = _cache_path(name, {"h": h, "seed": seed, **key})
    if path:
        hit = _cache_read(path)
        if hit is not None:
            return hit
    pts, tri = _gmsh_outline(name, what, outline, h, seed)
    if path:
        _cache_write(path, pts, tri)
    return pts, tri


def _gmsh_outline(name, what, outline, h, seed):
    with _gmsh_model(name) as gmsh:
        try:
            g = gmsh.model.geo
            g.addPlaneSurface([g.addCurveLoop(outline(g))])
            g.synchronize()
            _size_field(gmsh, h, seed)
            gmsh.model.mesh.generate(2)
            return _extract(gmsh, what)
        except MeshError:
            raise
        except Exception as exc:
            raise MeshError(f"gmsh failed to mesh the {what}: {exc}") from None


def rectangle(width, height, element_size, seed=0, origin=(0.0, 0.0), material=0, body=0
              ) -> TriMesh:
    """Unstructured triangles of [x0, x0+width] x [y0, y0+height] (gmsh Frontal-Delaunay).

    element_size [m] is the target edge length h. `seed` (int) makes the mesh
    reproducible: the same seed gives identical arrays; a different seed gives a
    different mesh, by (1) a seeded +-5 % plane-wave modulation of the gmsh size field
    (changes the connectivity) and (2) a seeded perturbation of interior nodes of up to
    0.15 h (see `_perturb`; never inverts a triangle). seed=None: plain gmsh mesh of
    uniform size, no perturbation. Boundary nodes stay exactly on the four sides.
    """
    w = _positive("width", width)
    hgt = _positive("height", height)
    h = _positive("element_size", element_size)
    x0, y0 = _point2("origin", origin)
    seed = _int_arg("seed", seed, allow_none=True, minimum=0)
    material, body = _int_arg("material", material), _int_arg("body", body)
    _check_size("rectangle", w * hgt, h)
    what = f"rectangle {w:g} x {hgt:g} m, element_size {h:g} m"
    def outline(g):
        # mesh in local coordinates (origin at the corner), shift afterwards exactly
        corners = [(0.0, 0.0), (w, 0.0), (w, hgt), (0.0, hgt)]
        p = [g.addPoint(x, y, 0.0, h) for x, y in corners]
        return [g.addLine(p[k], p[(k + 1) % 4]) for k in range(4)]

    pts, tri = _mesh_outline("rectangle", what, outline, h, seed, {"width": w, "height": hgt})
    # snap the sides exactly (gmsh puts them there up to round-off)
    for col, val in ((0, 0.0), (0, w), (1, 0.0), (1, hgt)):
        pts[np.abs(pts[:, col] - val) <= 1e-9 * h, col] = val
    m, _ = check_and_repair(TriMesh(pts, tri))
    if seed is not None:
        m = _perturb(m, PERTURBATION * h, np.random.default_rng([int(seed), 0xF0DE]))
    m.points += np.array([x0, y0])
    return _finish(m.points, m.triangles, material, body)


def disc(diameter, element_size, seed=0, center=(0.0, 0.0), material=0, body=0) -> TriMesh:
    """Unstructured triangles of a disc of the given diameter (Brazilian disc specimen).

    Boundary nodes lie on the circle (projected onto it to round-off). Seeding as in
    `rectangle`.
    """
    dia = _positive("diameter", diameter)
    h = _positive("element_size", element_size)
    cx, cy = _point2("center", center)
    seed = _int_arg("seed", seed, allow_none=True, minimum=0)
    material, body = _int_arg("material", material), _int_arg("body", body)
    R = 0.5 * dia
    _check_size("disc", np.pi * R * R, h)
    what = f"disc of diameter {dia:g} m, element_size {h:g} m"
    def outline(g):
        c = g.addPoint(0.0, 0.0, 0.0, h)
        ang = np.arange(4) * 0.5 * np.pi
        p = [g.addPoint(R * np.cos(t), R * np.sin(t), 0.0, h) for t in ang]
        return [g.addCircleArc(p[k], c, p[(k + 1) % 4]) for k in range(4)]

    pts, tri = _mesh_outline("disc", what, outline, h, seed, {"diameter": dia})
    m, _ = check_and_repair(TriMesh(pts, tri))  # drops the unused centre node
    on = boundary_nodes(m)
    r = np.hypot(m.points[on, 0], m.points[on, 1])
    if np.any(np.abs(r - R) > 1e-6 * R):
        raise MeshError(f"gmsh boundary node off the circle in the {what}")
    m.points[on] *= (R / r)[:, None]
    if seed is not None:
        m = _perturb(m, PERTURBATION * h, np.random.default_rng([int(seed), 0xD15C]))
    m.points += np.array([cx, cy])
    return _finish(m.points, m.triangles, material, body)


def structured_rectangle(width, height, nx, ny, origin=(0.0, 0.0), pattern="alternating",
                         material=0, body=0) -> TriMesh:
    """Structured triangulation of an nx x ny grid of cells (pure numpy, no gmsh).

    pattern "right": every cell split by its (lower-left, upper-right) diagonal;
    "alternating": the diagonal alternates like a chequerboard ((i + j) even -> the
    "right" diagonal), giving union-jack-like patches; "cross": a centre node per cell
    and four triangles. Nodes are numbered row by row (j * (nx + 1) + i), cell centres
    ("cross") after them.
    """
    w = _positive("width", width)
    hgt = _positive("height", height)
    x0, y0 = _point2("origin", origin)
    nx, ny = _int_arg("nx", nx, minimum=1), _int_arg("ny", ny, minimum=1)
    material, body = _int_arg("material", material), _int_arg("body", body)
    per = {"right": 2, "alternating": 2, "cross": 4}
    if pattern not in per:
        raise ConfigError(f"pattern must be one of {sorted(per)}, got {pattern!r}")
    if per[pattern] * nx * ny > MAX_GENERATED_TRIANGLES:
        raise ConfigError(f"structured_rectangle: {per[pattern] * nx * ny} triangles "
                          f"exceed the limit {MAX_GENERATED_TRIANGLES}")
    xs = np.linspace(x0, x0 + w, nx + 1)
    ys = np.linspace(y0, y0 + hgt, ny + 1)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    i, j = i.ravel(), j.ravel()
    n00 = j * (nx + 1) + i
    n10 = n00 + 1
    n01 = n00 + nx + 1
    n11 = n01 + 1
    if pattern == "right":
        tri = np.concatenate([np.stack([n00, n10, n11], 1), np.stack([n00, n11, n01], 1)])
    elif pattern == "alternating":
        even = (i + j) % 2 == 0
        t1 = np.where(even[:, None], np.stack([n00, n10, n11], 1), np.stack([n00, n10, n01], 1))
        t2 = np.where(even[:, None], np.stack([n00, n11, n01], 1), np.stack([n10, n11, n01], 1))
        tri = np.concatenate([t1, t2])
    else:
        cen = len(pts) + np.arange(nx * ny)
        cpts = np.stack([0.5 * (xs[i] + xs[i + 1]), 0.5 * (ys[j] + ys[j + 1])], axis=1)
        pts = np.concatenate([pts, cpts])
        tri = np.concatenate([np.stack([n00, n10, cen], 1), np.stack([n10, n11, cen], 1),
                              np.stack([n11, n01, cen], 1), np.stack([n01, n00, cen], 1)])
    return _finish(pts, tri, material, body)


# ------------------------------------------------------------------------------- I/O

#: cell-data names read as physical tags, in order of preference
TAG_KEYS = ("gmsh:physical", "cell_tags", "medit:ref")


def ring_disc(diameter, n_rings, center=(0.0, 0.0), material=0, body=0) -> TriMesh:
    """Structured triangles of a disc (pure numpy, no gmsh): 6 n_rings^2 triangles.

    Ring k = 1 .. n_rings (radius k R / n_rings) holds 6 k nodes at equal angles; the
    centre is node 0. Two consecutive rings are stitched by walking both in angle order
    (the next triangle takes the node whose angle comes first), so every triangle is
    nearly equilateral and the element size is about R / n_rings everywhere. For
    benchmarks and hosts without gmsh; lab tests use the unstructured `disc`.
    """
    dia = _positive("diameter", diameter)
    cx, cy = _point2("center", center)
    n = _int_arg("n_rings", n_rings, minimum=1)
    material, body = _int_arg("material", material), _int_arg("body", body)
    if 6 * n * n > MAX_GENERATED_TRIANGLES:
        raise ConfigError(f"ring_disc: {6 * n * n} triangles exceed the limit {MAX_GENERATED_TRIANGLES}")
    R = 0.5 * dia
    pts = [np.zeros((1, 2))]
    start = [0]  # first node of ring k
    for k in range(1, n + 1):
        a = 2.0 * np.pi * np.arange(6 * k) / (6 * k)
        start.append(start[-1] + (1 if k == 1 else 6 * (k - 1)))
        pts.append(R * k / n * np.stack([np.cos(a), np.sin(a)], 1))
    tri = []
    for k in range(1, n + 1):
        n_in, n_out = max(6 * (k - 1), 1), 6 * k
        s_in, s_out = start[k - 1], start[k]
        i = j = 0
        while j < n_out or (k > 1 and i < n_in):
            # advance the ring whose next node comes first in angle (the inner ring's
            # centre "ring" has one node and never advances)
            take_outer = j < n_out and (k == 1 or i >= n_in or (j + 1) / n_out <= (i + 1) / n_in)
            a, b = s_in + i % n_in, s_out + j % n_out
            if take_outer:
                tri.append((a, b, s_out + (j + 1) % n_out))
                j += 1
            else:
                tri.append((a, b, s_in + (i + 1) % n_in))
                i += 1
    P = np.concatenate(pts) + np.array([cx, cy])
    return _finish(P, np.asarray(tri, np.int64), material, body)


def load(path, material_tags=None, *, tol=DEFAULT_TOL, return_repairs=False):
    """Read a triangle mesh from any file meshio reads (msh 2.2/4.1, vtk, vtu, xdmf, ...).

    Only 3-node "triangle" cells are used; vertex and line cells are ignored; any other
    2-D or 3-D cell (triangle6, quad, tetra, ...) is a MeshError. Material per triangle:
    from the cell data "gmsh:physical" (else "cell_tags", else "medit:ref"), mapped
    through `material_tags` {tag: material_id} if given, otherwise the distinct tags in
    sorted order become 0..k-1; a file with none of these but a "material" cell array
    (as written by `to_meshio`) keeps those ids as they are; no tags -> material 0.
    Body: edge-connected components, 0... The mesh goes through `check_and_repair`
    (repairs are logged; `return_repairs=True` returns (mesh, repairs)).
    """
    import meshio

    p = os.fspath(path)
    if not os.path.exists(p):
        raise MeshError(f"mesh file {p!r} does not exist")
    chatter = io.StringIO()  # meshio prints parse errors and calls sys.exit() on some
    try:
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            mm = meshio.read(p)
    except (Exception, SystemExit) as exc:
        said = " ".join(chatter.getvalue().split())
        reason = " ".join(str(exc).split()) if not isinstance(exc, SystemExit) else ""
        reason = "; ".join(r for r in (said, reason) if r) or "no message"
        raise MeshError(f"cannot read mesh file {p!r}: {type(exc).__name__}: {reason}") from None

    blocks, other = [], []
    for k, cb in enumerate(mm.cells):
        if cb.type == "triangle":
            blocks.append(k)
        elif cb.type.startswith("triangle") or cb.type == "VTK_LAGRANGE_TRIANGLE":
            raise MeshError(f"mesh file {p!r} has {len(cb.data)} {cb.type} cells: only "
                            f"3-node (linear) triangles are supported; re-mesh with "
                            f"element order 1")
        elif cb.type == "vertex" or cb.type.startswith("line") or cb.type == "VTK_LAGRANGE_CURVE":
            continue
        else:
            other.append(cb.type)
    if other:
        raise MeshError(f"mesh file {p!r} has unsupported cells {sorted(set(other))}: only "
                        f"3-node triangles are supported")
    if not blocks:
        found = sorted({cb.type for cb in mm.cells}) or "none"
        raise MeshError(f"mesh file {p!r} has no triangle cells (cell types: {found})")
    tri = np.concatenate([np.asarray(mm.cells[k].data, dtype=np.int64) for k in blocks])

    pts = np.asarray(mm.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise MeshError(f"mesh file {p!r}: points have shape {pts.shape}, expected (n, 2|3)")
    if pts.shape[1] == 3 and len(pts):
        with np.errstate(all="ignore"):
            zr = float(np.ptp(pts[:, 2]))
            ext = float(np.ptp(pts[:, :2], axis=0).max())
        if zr > 1e-9 * max(ext, np.finfo(float).tiny):
            raise MeshError(f"mesh file {p!r} is not planar: z varies by {zr:.3g} "
                            f"(x-y extent {ext:.3g}); a 2-D mesh in the x-y plane is needed")

    key = next((k for k in TAG_KEYS if k in mm.cell_data), None)
    raw_material = key is None and "material" in mm.cell_data
    if raw_material:
        key = "material"
    if key is None:
        if material_tags:
            raise MeshError(f"mesh file {p!r} has no physical tags (looked for "
                            f"{', '.join(TAG_KEYS)}) but material_tags was given")
        material = np.zeros(len(tri), dtype=np.int64)
    else:
        tags = np.concatenate([np.asarray(mm.cell_data[key][k]).reshape(-1) for k in blocks])
        if len(tags) != len(tri) or not np.all(np.isfinite(tags)) or np.any(tags != np.round(tags)):
            raise MeshError(f"mesh file {p!r}: cell data {key!r} is not one integer per triangle")
        tags = tags.astype(np.int64)
        uniq, inv = np.unique(tags, return_inverse=True)
        if material_tags is not None:
            missing = [int(t) for t in uniq if int(t) not in material_tags]
            if missing:
                raise MeshError(
                    f"mesh file {p!r}: physical tag(s) {missing} ({key}) have no entry in "
                    f"material_tags {dict(material_tags)}")
            ids = [material_tags[int(t)] for t in uniq]
            if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in ids):
                raise ConfigError(f"material_tags values must be integer material ids, "
                                  f"got {dict(material_tags)}")
            material = np.array(ids, dtype=np.int64)[inv]
        elif raw_material:
            material = tags
        else:
            material = inv.astype(np.int64)

    mesh, repairs = check_and_repair(TriMesh(pts, tri, material), tol=tol)
    mesh.body = connected_components(mesh)
    return (mesh, repairs) if return_repairs else mesh


def to_meshio(mesh: TriMesh):
    """A meshio.Mesh of the TriMesh (points padded to 3-D, cell data "material", "body"),
    e.g. `to_meshio(m).write("specimen.vtu")`. `load` reads it back with the same ids."""
    import meshio

    pts = np.zeros((len(mesh.points), 3))
    pts[:, :2] = mesh.points
    return meshio.Mesh(pts, [("triangle", mesh.triangles.astype(np.int64))],
                       cell_data={"material": [mesh.material.astype(np.int64)],
                                  "body": [mesh.body.astype(np.int64)]})
