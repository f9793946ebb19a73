"""Contact broad phase (spec section 5) against the O(N^2) brute-force search.

Criterion (kernels/contact_broad.py): couple (i, j) iff |c_i - c_j| <= r_i + r_j + buffer,
c the current centroid, r the bounding radius about it. Exclusions: same unbreakable
body, shared intact joint; only triangles with a free edge take part.
"""
import numpy as np
import pytest

from warpfdem import Material, ModelBuilder, TriMesh
from warpfdem.broad_phase import (
    BroadPhase, active_triangles, brute_force_couples, joint_pairs, triangle_groups, triangle_vertices,
)
from warpfdem.mesh import structured_rectangle


def _soup(n, rng, origin=(-3.0, -2.0), extent=(5.0, 4.0), size=(0.03, 0.4)):
    """n separate random triangles (each its own 3 points) of log-uniform size, any orientation."""
    c = np.asarray(origin) + rng.random((n, 2)) * np.asarray(extent)
    s = np.exp(rng.uniform(np.log(size[0]), np.log(size[1]), n))
    ang = rng.uniform(0, 2 * np.pi, n)[:, None] + np.array([0.0, 2.1, 4.2])[None, :] + rng.uniform(-0.4, 0.4, (n, 3))
    rad = s[:, None] * rng.uniform(0.5, 1.0, (n, 3))
    pts = c[:, None, :] + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    return TriMesh(pts.reshape(-1, 2), np.arange(3 * n).reshape(n, 3))


def _model(meshes, device, precision="float64"):
    b = ModelBuilder()
    b.add_material(Material())
    for mesh, kw in meshes:
        b.add_body(mesh, **kw)
    return b.finalize(device=device, precision=precision)


def _pairs_set(a):
    return set(map(tuple, np.asarray(a).tolist()))


def _check_list(bp):
    raw = bp.raw_couples()
    assert len(raw) == bp.n_couples <= bp.capacity
    assert np.all(raw[:, 0] < raw[:, 1])
    assert len(np.unique(raw, axis=0)) == len(raw), "duplicate couples in the device list"


def _reference(model, state, buffer):
    """Independent reference: active set, exclusions and criterion built from the model's host data."""
    js = state.joint_state.numpy()[: model.n_joints]
    return brute_force_couples(triangle_vertices(model, state.u.numpy()), active_triangles(model, js), buffer,
                               group=triangle_groups(model), excluded_pairs=joint_pairs(model))


def _overlapping(P, active):
    """Pairs (i < j) of active triangles (vertices P (m, 3, 2)) that intersect or touch (separating axes)."""
    idx = np.nonzero(active)[0]
    i, j = np.triu_indices(len(idx), 1)
    A, B = P[idx[i]], P[idx[j]]
    e = np.concatenate([np.roll(A, -1, 1) - A, np.roll(B, -1, 1) - B], 1)  # (k, 6, 2) edges
    ax = np.stack([-e[..., 1], e[..., 0]], -1)
    pa = np.einsum("kad,kvd->kav", ax, A)
    pb = np.einsum("kad,kvd->kav", ax, B)
    gap = np.maximum(pb.min(-1) - pa.max(-1), pa.min(-1) - pb.max(-1)).max(-1)
    hit = gap <= 0
    return set(zip(idx[i][hit].tolist(), idx[j][hit].tolist()))


# ---------------------------------------------------------------------------- reference

def test_brute_force_criterion_boundary():
    """Two equilateral triangles (r = 1) at centroid distance just inside / outside 2 + buffer."""
    tri = np.stack([np.cos([0, 2 * np.pi / 3, 4 * np.pi / 3]), np.sin([0, 2 * np.pi / 3, 4 * np.pi / 3])], 1)
    buf = 0.25
    for d, expect in [(2.25 - 1e-9, 1), (2.25 + 1e-9, 0)]:
        X = np.stack([tri, tri + [d, 0.0]])
        assert len(brute_force_couples(X, np.array([True, True]), buf)) == expect
    X = np.stack([tri, tri + [1.0, 0.0], tri + [0.0, 1.0]])
    assert _pairs_set(brute_force_couples(X, np.ones(3, bool), 0.0)) == {(0, 1), (0, 2), (1, 2)}
    assert _pairs_set(brute_force_couples(X, np.ones(3, bool), 0.0, group=[-1, 4, 4])) == {(0, 1), (0, 2)}
    assert _pairs_set(brute_force_couples(X, np.array([0, 2]), 0.0, excluded_pairs=[[2, 0]])) == set()


# -------------------------------------------------------------------- (a) triangle soups

@pytest.mark.parametrize("seed", [0, 1])
def test_soup_matches_brute_force(device, seed):
    rng = np.random.default_rng(seed)
    n = 400
    model = _model([(_soup(n, rng), {})], device)
    assert model.n_joints == 0 and model.n_triangles == n
    state = model.state()
    state.set_displacement(rng.normal(scale=0.02, size=(model.n_nodes, 2)) + [-0.5, 0.3])
    buffer = 0.05
    bp = BroadPhase(model, buffer=buffer)
    bp.detect(state)
    assert bp.n_active == n
    _check_list(bp)
    ref = _reference(model, state, buffer)
    assert len(ref) > 200  # a dense soup: many couples, many near misses
    assert _pairs_set(bp.couples()) == _pairs_set(ref)
    # every triangle pair of the soup whose bounding circles overlap is listed (buffer 0 is a subset)
    assert _pairs_set(_reference(model, state, 0.0)) <= _pairs_set(ref)


def test_soup_float32(device):
    """float32 model: only pairs within rounding of the criterion boundary may differ."""
    rng = np.random.default_rng(7)
    model = _model([(_soup(300, rng, origin=(-40.0, -60.0)), {})], device, precision="float32")
    state = model.state()
    buffer = 0.05
    bp = BroadPhase(model, buffer=buffer)
    bp.detect(state)
    _check_list(bp)
    got, ref = _pairs_set(bp.couples()), _pairs_set(_reference(model, state, buffer))
    P = triangle_vertices(model, state.u.numpy())
    c = P.mean(1)
    r = np.sqrt(((P - c[:, None]) ** 2).sum(-1)).max(1)
    for i, j in got ^ ref:
        margin = np.linalg.norm(c[i] - c[j]) - (r[i] + r[j] + buffer)
        assert abs(margin) < 1e-5 * (1 + np.abs(c[[i, j]]).max()), (i, j, margin)
    assert len(got ^ ref) <= 2


# -------------------------------------------------------------------- (b) fractured mesh

def _components(n_tri, pairs):
    parent = np.arange(n_tri)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in pairs:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(a) for a in range(n_tri)])


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_device_active_set_is_the_host_reference(device, precision):
    """update_active builds the active set on the device: ``active`` = the ascending ids of
    active_triangles (padded with 0), ``active_nodes`` = np.unique of their nodes (padded with the
    first), the cell 2 (r + buffer) from the largest bounding radius of the active triangles at the
    current positions (float64); an update with no change reports none and keeps the cell; a
    break inside the active set asks for a re-detection without changing the set; a checkpointed
    broad phase resumes the same bookkeeping."""
    rng = np.random.default_rng(21)
    specimen = structured_rectangle(1.0, 0.5, 14, 7)
    platen = structured_rectangle(1.2, 0.1, 6, 1, origin=(-0.1, 0.52))
    model = _model([(specimen, {}), (platen, dict(rigid=True, velocity=(0.0, -1.0)))], device, precision)
    nj, tri_nodes, X = model.n_joints, model.layout.tri_nodes, model.layout.X
    state = model.state()
    bp = BroadPhase(model, buffer=0.01)
    js = np.zeros(nj, np.int32)
    order = rng.permutation(nj)
    # past 3/4 of the joints broken, a further break mostly joins no new triangle
    prev, same = None, 0
    for k in (0, 7, 40, nj // 2, (3 * nj) // 4, (3 * nj) // 4 + 1, (3 * nj) // 4 + 2, (3 * nj) // 4 + 3):
        js[order[:k]] = 2
        state.joint_state.assign(js)
        u = rng.normal(scale=2e-3, size=(model.n_nodes, 2))
        state.set_displacement(u)
        cell = bp.cell
        due = bp.update_active(state)
        ref = active_triangles(model, js)
        ids = np.nonzero(ref)[0]
        nodes = np.unique(tri_nodes[ids])
        assert bp.n_active == len(ids) and bp._active_nodes_count == len(nodes)
        assert np.array_equal(bp.active_mask(), ref)
        a = bp.active.numpy()
        assert np.array_equal(a[: len(ids)], ids) and not a[len(ids):].any()
        an = bp.active_nodes.numpy()
        assert np.array_equal(an[: len(nodes)], nodes) and (an[len(nodes):] == nodes[0]).all()
        P = (X + state.u.numpy().astype(np.float64))[tri_nodes[ids]]
        r = np.sqrt(((P - P.mean(1, keepdims=True)) ** 2).sum(-1)).max()
        # the kernel adds X and u as the model stores them (float32 here: X rounded to 1e-7 relative)
        tol = 1e-12 if precision == "float64" else 1e-6
        assert due  # the first update, or joints broke
        if prev is None or not np.array_equal(ref, prev):
            assert bp.cell == pytest.approx(2.0 * (r + bp.buffer), rel=tol)
        else:  # the break joined no triangle (both were active): the set and its cell stay
            assert bp.cell == cell
            same += 1
        prev = ref
    assert same >= 1
    # nothing changed since: no re-detection asked, the cell as it was, the arrays as they were
    cell, a = bp.cell, bp.active.numpy().copy()
    state.set_displacement(rng.normal(scale=2e-3, size=(model.n_nodes, 2)))
    assert not bp.update_active(state) and bp.cell == cell and np.array_equal(bp.active.numpy(), a)
    # a checkpointed broad phase: the next break is seen the same way by a fresh one
    d = bp.state_dict()
    fresh = BroadPhase(model, buffer=0.01)
    fresh.load_state_dict(d)
    assert fresh.has_active_set and np.array_equal(fresh.active_mask(), bp.active_mask())
    assert not fresh.update_active(state)
    js[order[-1]] = 2
    state.joint_state.assign(js)
    assert fresh.update_active(state) == bp.update_active(state) is True
    assert fresh.n_active == bp.n_active and fresh.cell == bp.cell


def test_fractured_mesh(device):
    rng = np.random.default_rng(3)
    specimen = structured_rectangle(2.0, 1.0, 16, 8, origin=(-1.0, -0.5))
    platen = structured_rectangle(3.0, 0.2, 9, 1, origin=(-1.0, 0.52))
    block = structured_rectangle(0.6, 0.6, 3, 3, origin=(1.02, -0.1))
    model = _model([(specimen, {}), (platen, dict(rigid=True, velocity=(0.0, -1.0))),
                    (block, dict(breakable=False))], device)
    n_split, nj = model.n_split, model.n_joints
    je = model.layout.joint_edges
    state = model.state()
    buffer = 0.03
    bp = BroadPhase(model, buffer=buffer)

    # intact specimen: only its boundary ring, the platen and the block boundary take part
    bp.detect(state)
    _check_list(bp)
    assert _pairs_set(bp.couples()) == _pairs_set(_reference(model, state, buffer))
    interior = ~active_triangles(model)
    assert interior[:n_split].sum() > 100
    assert not np.isin(bp.couples(), np.nonzero(interior)[0]).any()
    groups = triangle_groups(model)
    assert all(groups[i] < 0 or groups[i] != groups[j] for i, j in bp.couples())
    assert any(groups[i] >= 0 and groups[j] >= 0 for i, j in bp.couples())  # platen against block
    assert not bp.update_active(state)  # nothing broke

    # break 35 % of the joints, in place: their triangles become active, but a pair that
    # shares a joint stays out of the broad phase (the joint-contact kernel handles it)
    js = (rng.random(nj) < 0.35).astype(np.int32)
    state.joint_state.assign(js)
    assert bp.update_active(state) and bp.needs_redetection()
    bp.detect(state)
    assert not bp.needs_redetection()
    got = _pairs_set(bp.couples())
    assert got == _pairs_set(_reference(model, state, buffer))
    broken = _pairs_set(np.sort(je[js != 0][:, [0, 2]], 1))
    intact = _pairs_set(np.sort(je[js == 0][:, [0, 2]], 1))
    assert broken and not (broken & got)
    assert not (intact & got)
    inactive = np.nonzero(~active_triangles(model, js))[0]
    assert len(inactive) > 0 and not np.isin(bp.couples(), inactive).any()

    # move the pieces (connected through intact joints) apart: random rigid motions
    comp = _components(n_split, np.sort(je[js == 0][:, [0, 2]], 1))
    roots = np.unique(comp)
    assert len(roots) > 5
    u = np.zeros((model.n_nodes, 2))
    X = model.layout.X
    for rt in roots:
        tris = np.nonzero(comp == rt)[0]
        nodes = np.concatenate([3 * tris, 3 * tris + 1, 3 * tris + 2])
        c0 = X[nodes].mean(0)
        a = rng.normal(scale=0.1)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        u[nodes] = (X[nodes] - c0) @ R.T + c0 - X[nodes] + rng.normal(scale=0.08, size=2)
    state.set_displacement(u)
    bp.detect(state)
    _check_list(bp)
    got = _pairs_set(bp.couples())
    assert got == _pairs_set(_reference(model, state, buffer))
    assert not (intact & got) and not (broken & got)

    # a joint between two triangles that are active already breaks: no new active triangle;
    # a re-detection is requested (free surface changed) and the pair stays the joint's
    act = active_triangles(model, js)
    cand = np.nonzero((js == 0) & act[je[:, 0]] & act[je[:, 2]])[0]
    assert len(cand)
    state.set_displacement(np.zeros((model.n_nodes, 2)))
    bp.detect(state)
    pair = tuple(sorted(je[cand[0], [0, 2]].tolist()))
    assert pair not in _pairs_set(bp.couples())
    js[cand[0]] = 2
    state.joint_state.assign(js)
    gen = bp.generation
    assert bp.update_active(state) and bp.needs_redetection()
    assert bp.generation == gen and np.array_equal(bp.active_mask(), act)
    bp.detect(state)
    assert pair not in _pairs_set(bp.couples())
    assert _pairs_set(bp.couples()) == _pairs_set(_reference(model, state, buffer))
    assert not bp.update_active(state)


# ---------------------------------------------------------------------- (c) overflow

def test_overflow_grows(device):
    rng = np.random.default_rng(11)
    model = _model([(_soup(300, rng), {})], device)
    state = model.state()
    bp = BroadPhase(model, buffer=0.04, capacity=4)
    gen0 = bp.generation
    n = bp.detect(state)
    ref = _reference(model, state, 0.04)
    assert n == len(ref) > 4 and bp.capacity >= n
    assert bp.generation > gen0  # the list was re-allocated: whoever captured it must recapture
    _check_list(bp)
    assert _pairs_set(bp.couples()) == _pairs_set(ref)
    # a second detection fits: no growth, same couples
    cap, gen = bp.capacity, bp.generation
    bp.detect(state)
    assert (bp.capacity, bp.generation) == (cap, gen)
    assert _pairs_set(bp.couples()) == _pairs_set(ref)


# ------------------------------------------------------------------- (d) Verlet buffer

def test_verlet_flag(device):
    rng = np.random.default_rng(5)
    model = _model([(_soup(200, rng), {})], device)
    state = model.state()
    buffer = 0.06
    bp = BroadPhase(model, buffer=buffer)
    assert bp.needs_redetection()  # never detected
    bp.update(state)
    assert not bp.needs_redetection()
    old = _pairs_set(bp.couples())

    # every node moves by just under buffer/2 in a random direction: no re-detection needed,
    # and every pair of triangles that overlaps now was already listed
    ang = rng.uniform(0, 2 * np.pi, model.n_nodes)
    step = 0.49 * buffer * np.stack([np.cos(ang), np.sin(ang)], 1)
    state.set_displacement(step)
    bp.check_travel(state)
    assert not bp.needs_redetection()
    assert bp.max_travel.numpy()[0] == pytest.approx(0.49 * buffer, rel=1e-9)
    now = _overlapping(triangle_vertices(model, state.u.numpy()), np.ones(model.n_triangles, bool))
    assert len(now - _overlapping(triangle_vertices(model, np.zeros_like(step)), np.ones(model.n_triangles, bool))) > 0
    assert len(now) > 20 and now <= old
    assert not bp.update(state)

    # one node beyond buffer/2: re-detection requested, and detect clears it
    u = step.copy()
    u[17] = [0.51 * buffer, 0.0]
    state.set_displacement(u)
    bp.check_travel(state)
    assert bp.needs_redetection()
    assert bp.update(state)
    assert not bp.needs_redetection() and bp.max_travel.numpy()[0] == 0.0
    assert _pairs_set(bp.couples()) == _pairs_set(_reference(model, state, buffer))
    # travel is measured from the new detection
    bp.check_travel(state)
    assert not bp.needs_redetection()


def test_growing_active_set_keeps_the_travel_launch_within_a_power_of_two(device):
    """Breaking joints in stages grows the active set; the travel check launches the active nodes'
    count rounded up to a power of two (padding repeats an active node), so `generation` (graphs
    must be recaptured) moves only when that count crosses one, and the largest travel is still
    exactly the largest over the active nodes."""
    from warpfdem.broad_phase import bucket_lanes

    assert [bucket_lanes(n, 1, 100) for n in (1, 2, 3, 4, 5, 64, 65, 100, 1000)] == [1, 2, 4, 4, 8, 64, 100, 100, 100]
    assert bucket_lanes(0, 1, 0) == 1 and bucket_lanes(3, 64, 1000) == 64
    rng = np.random.default_rng(4)
    model = _model([(structured_rectangle(1.0, 1.0, 12, 12), dict(breakable=True))], device)
    nj = model.n_joints
    tri_nodes = model.layout.tri_nodes
    state = model.state()
    bp = BroadPhase(model, buffer=0.01)
    js = np.zeros(nj, np.int32)
    order = rng.permutation(nj)
    seen = []
    for k in np.linspace(0, nj, 25).astype(int)[1:]:
        js[order[:k]] = 2
        state.joint_state.assign(js)
        gen = bp.generation
        bp.update_active(state)
        active = active_triangles(model, js)
        n_nodes = len(np.unique(tri_nodes[active]))
        assert bp._active_nodes_count == n_nodes
        lanes = bucket_lanes(n_nodes, 1, model.n_nodes)
        changed = bp.generation != gen
        assert changed == (not seen or lanes != seen[-1])
        seen.append(lanes)
        # travel: random displacements, the largest over the active nodes (none of the others)
        u = rng.normal(scale=1e-3, size=(model.n_nodes, 2))
        u[~np.isin(np.arange(model.n_nodes), tri_nodes[active])] = 1.0  # far off, but inactive
        bp.detect(state)  # u_ref = 0 (state.u is still zero here)
        state.set_displacement(u)
        bp.check_travel(state)
        nodes = np.unique(tri_nodes[active])
        assert np.isin(bp.active_nodes.numpy()[:lanes], nodes).all()  # the padding lanes too
        assert bp.max_travel.numpy()[0] == pytest.approx(np.linalg.norm(u[nodes], axis=1).max(), rel=1e-12)
        state.set_displacement(np.zeros_like(u))
    assert len(set(seen)) < len(seen) // 2  # most stages kept the launch (and a captured graph)


# ------------------------------------------------------------------- (e) graph capture

def test_graph_capture(device):
    """Travel check + conditional re-detection captured once (CPU graph), replayed as nodes move.

    On CUDA (Warp 1.19.0, driver 580, H200: gpu_round part tests at 34e1960) the graph does not instantiate
    ("Graph creation error: invalid argument"), the error CUDA gives for allocation nodes in a conditional
    body (NVIDIA/warp#866): the likely one is the hash grid's build (not bisected). The Solver never captures a
    detection (it re-detects between captured chunks), so this documents the limit: it fails the day a
    Warp release lifts it, and then the conditional re-detection is worth timing in the step."""
    import warp as wp

    rng = np.random.default_rng(2)
    model = _model([(_soup(300, rng), {})], device)
    state = model.state()
    buffer = 0.05
    bp = BroadPhase(model, buffer=buffer, capacity=50_000)
    bp.detect(state)
    with wp.ScopedCapture(device=model.device) as cap:
        bp.check_travel(state)
        wp.capture_if(bp.redetect, on_true=lambda: bp.launch_detection(state))
    ang = rng.uniform(0, 2 * np.pi, model.n_nodes)
    direction = np.stack([np.cos(ang), np.sin(ang)], 1)
    # travel since the last detection: 0.2, 0.45, 0.7 (> 1/2: re-detect), then 0.8 - 0.7
    for scale, redetects in [(0.2, False), (0.45, False), (0.7, True), (0.8, False)]:
        state.set_displacement(scale * buffer * direction)
        before = bp.couples()
        if model.device.is_cuda:
            with pytest.raises(RuntimeError, match="Graph creation error"):
                wp.capture_launch(cap.graph)
            return
        wp.capture_launch(cap.graph)
        assert not bp.grow_if_needed(state)
        assert not bp.needs_redetection()
        travelled = np.abs(state.u.numpy() - bp.u_ref.numpy()).max() > 0
        assert travelled != redetects
        if redetects:
            assert _pairs_set(bp.couples()) == _pairs_set(_reference(model, state, buffer))
        else:
            assert _pairs_set(bp.couples()) == _pairs_set(before)
            assert 2 * bp.max_travel.numpy()[0] <= buffer
