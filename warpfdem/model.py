"""ModelBuilder -> Model: the static part of a scene (topology, materials, loads) on a device.

`ModelBuilder.finalize` lays the scene out on the host as a typed :class:`~warpfdem.layout.Layout`
(numbering: warpfdem.layout), in named pieces: topology, property tables, reference geometry,
boundary conditions, loads; the Model uploads what the kernels read and keeps the Layout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import warp as wp

from . import mesh as meshmod
from .device import resolve_device, scalar_type
from .errors import ConfigError, MeshError
from .layout import KIND_CONTINUOUS, KIND_RIGID, KIND_SPLIT, Layout
from .materials import PLANES, JointProperties, Material
from .memory import check as check_memory
from .mesh import TriMesh
from .state import Control, State, bc_triangles

from warpfdem.kernels.cst import MAT_COLUMNS, MAT_DENSITY, MAT_LAMBDA, MAT_MU, MAT_VISCOSITY, material_row
from warpfdem.kernels.joints import (
    JP_COLUMNS, JP_COHESION, JP_G1, JP_G2, JP_PENALTY, JP_SOFTENING, JP_TAN_PHI, JP_TENSILE,
    derived_joint_columns, joint_row,
)
from warpfdem.kernels.step import (
    BC_X, BC_Y, LOAD_NODAL, LOAD_PRESSURE, LOAD_TRACTION, TRI_HAS_BC, TRI_HAS_LOAD, TRI_MATERIAL_SHIFT,
    split_work_slots,
)

Selector = Callable[[np.ndarray], np.ndarray]


@dataclass
class _Body:
    mesh: TriMesh
    materials: list  # material id per mesh material index
    breakable: bool
    rigid: bool
    velocity: tuple | None
    program: int


@dataclass
class _NodeSpec:
    where: Selector | None
    body: int | None
    value: tuple
    components: int
    program: int


@dataclass
class _EdgeSpec:
    where: Selector | None
    body: int | None
    value: tuple
    kind: int
    program: int


class ModelBuilder:
    """Collects bodies, materials, boundary conditions and loads; `finalize` makes a Model.

    Selections (`where`) are functions of reference coordinates X [m], shape (n, 2),
    returning a boolean mask; they are evaluated on the final (split) nodes, or on the
    midpoints of the free edges for edge loads.
    """

    def __init__(self, plane: str = "strain", gravity=(0.0, 0.0), reorder: bool = True):
        if plane not in PLANES:
            raise ConfigError(f"solver.plane = {plane!r}: must be one of {PLANES}")
        self.plane = plane
        #: number each body's triangles along a space-filling curve (memory locality on the GPU)
        self.reorder = bool(reorder)
        self.gravity = tuple(float(g) for g in gravity)
        self.materials: list[Material] = []
        self._bodies: list[_Body] = []
        self._programs: list[tuple[float, float]] = [(0.0, 0.0)]
        self._velocity_specs: list[_NodeSpec] = []
        self._force_specs: list[_NodeSpec] = []
        self._edge_specs: list[_EdgeSpec] = []
        self._interfaces: dict[tuple[int, int], JointProperties] = {}

    # --- scene description -------------------------------------------------------------
    def add_material(self, material: Material) -> int:
        """Register a material; returns its id."""
        if not isinstance(material, Material):
            raise ConfigError("add_material expects a warpfdem.Material")
        self.materials.append(material)
        return len(self.materials) - 1

    def set_interface(self, material_a: int, material_b: int, props: JointProperties):
        """Override the joint properties between two materials (default: JointProperties.between)."""
        self._interfaces[tuple(sorted((material_a, material_b)))] = props

    def add_program(self, start: float = 0.0, ramp: float = 0.0) -> int:
        """A load programme: amplitude 0 before `start` [s], smooth ramp over `ramp` [s], then 1."""
        if not (start >= 0 and ramp >= 0 and math.isfinite(start + ramp)):
            raise ConfigError(f"program start={start!r}, ramp={ramp!r}: must be finite and >= 0 [s]")
        self._programs.append((float(start), float(ramp)))
        return len(self._programs) - 1

    def add_body(self, mesh: TriMesh, material=0, breakable: bool = True, rigid: bool = False,
                 velocity=None, program: int = 0) -> int:
        """Add a meshed body; returns its id.

        material: one material id for the whole mesh, or a sequence mapping the mesh's
        material indices to material ids. breakable: split topology with a joint on every
        interior edge; otherwise meshed continuously (shared nodes, no joints). rigid: no
        element forces; every node follows `velocity` [m/s] times the programme amplitude.
        """
        if not isinstance(mesh, TriMesh):
            raise ConfigError("add_body expects a warpfdem.mesh.TriMesh")
        mesh, _ = meshmod.check_and_repair(mesh)
        if self.reorder:
            mesh = meshmod.reorder_triangles(mesh, meshmod.spatial_order(mesh))
        mats = [material] * (int(mesh.material.max()) + 1 if len(mesh.material) else 1) if np.isscalar(material) else list(material)
        for m in mats:
            if not 0 <= m < len(self.materials):
                raise ConfigError(f"material id {m} is not defined (have {len(self.materials)})")
        if len(mesh.material) and mesh.material.max() >= len(mats):
            raise ConfigError(f"mesh uses material index {mesh.material.max()} but only {len(mats)} are mapped")
        if rigid:
            if velocity is None:
                raise ConfigError("a rigid body needs a prescribed velocity (velocity=(vx, vy))")
            breakable = False
        self._check_program(program)
        self._bodies.append(_Body(mesh, mats, bool(breakable), bool(rigid),
                                  None if velocity is None else tuple(map(float, velocity)), program))
        return len(self._bodies) - 1

    def prescribe_velocity(self, where: Selector, velocity=(0.0, 0.0), components: str = "xy",
                           program: int = 0, body: int | None = None):
        """Prescribe nodal velocity [m/s] (times the programme amplitude) on the selected nodes."""
        mask = (BC_X if "x" in components else 0) | (BC_Y if "y" in components else 0)
        if mask == 0 or set(components) - set("xy"):
            raise ConfigError(f"components = {components!r}: use 'x', 'y' or 'xy'")
        self._check_program(program)
        self._velocity_specs.append(_NodeSpec(where, body, tuple(map(float, velocity)), mask, program))

    def fix(self, where: Selector, components: str = "xy", body: int | None = None):
        """Zero velocity on the selected nodes."""
        self.prescribe_velocity(where, (0.0, 0.0), components, 0, body)

    def add_point_force(self, where: Selector, force, program: int = 0, body: int | None = None):
        """A force [N/m] at each selected mesh point, shared among the point's coincident split nodes."""
        self._check_program(program)
        self._force_specs.append(_NodeSpec(where, body, tuple(map(float, force)), 0, program))

    def add_edge_traction(self, where: Selector, traction, program: int = 0, body: int | None = None):
        """A fixed traction vector [Pa] on the selected free edges (per reference length)."""
        self._check_program(program)
        self._edge_specs.append(_EdgeSpec(where, body, tuple(map(float, traction)), LOAD_TRACTION, program))

    def add_edge_pressure(self, where: Selector, pressure: float, program: int = 0, body: int | None = None):
        """A follower pressure [Pa] (> 0 pushes inward) on the selected free edges."""
        self._check_program(program)
        self._edge_specs.append(_EdgeSpec(where, body, (float(pressure), 0.0), LOAD_PRESSURE, program))

    def _check_program(self, program):
        if not 0 <= program < len(self._programs):
            raise ConfigError(f"program {program} is not defined")

    # --- build -------------------------------------------------------------------------
    def finalize(self, device=None, precision: str = "float64", memory_limit=None, contact: bool = True) -> "Model":
        """Build the frozen Model on `device` ("cpu", "cuda", "cuda:0"; None = CUDA if present).

        Before anything is allocated on the device, the memory the scene will need (Model,
        State, Solver and, with `contact`, the contact arrays: warpfdem.memory.estimate) is
        compared with what the device has (or `memory_limit` bytes, or the environment's
        WARPFDEM_MEMORY_LIMIT); DeviceMemoryError names both if it does not fit.
        """
        scalar = scalar_type(precision)
        device = resolve_device(device)
        if not self._bodies:
            raise ConfigError("the scene has no bodies")
        layout = _assemble(self)
        check_memory(layout, device, precision, contact=contact, limit=memory_limit)
        return Model(layout, device=device, precision=precision, scalar=scalar)


def _assemble(b: ModelBuilder) -> Layout:
    """Host-side (numpy) layout of the whole scene, piece by piece."""
    topo, extras = _topology(b)
    tables = _property_tables(b, extras.joint_materials)
    geometry = _reference_geometry(topo, tables["mat"])
    bcs, bc_flags = _boundary_conditions(b, topo, extras.rigid_node_sets)
    loads, load_flags = _loads(b, topo)
    return Layout(plane=b.plane, gravity=b.gravity, materials=list(b.materials), programs=np.array(b._programs),
                  **topo, **tables, **geometry, tri_flags=bc_flags | load_flags, **bcs, **loads)


@dataclass
class _TopologyExtras:
    """What the topology piece hands the other pieces besides its Layout fields."""

    joint_materials: np.ndarray  # (nj, 2) int64: material ids of each joint's triangles A, B
    rigid_node_sets: list  # (body id, node ids) of each rigid body


def _cat(parts, shape, dtype):
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)


def _topology(b: ModelBuilder) -> tuple[dict, _TopologyExtras]:
    """Nodes, triangles, joints and the shared nodes' corner lists: the Layout's topology fields."""
    split = [i for i, body in enumerate(b._bodies) if body.breakable]
    shared = [i for i, body in enumerate(b._bodies) if not body.breakable]

    X_split, tri_mat_split, tri_body_split, origin_split = [], [], [], []
    joints, joint_pairs = [], []
    tri_offset = 0
    for bi in split:
        body = b._bodies[bi]
        m = body.mesh
        X_split.append(m.points[m.triangles].reshape(-1, 2))
        mats = np.asarray(body.materials)[m.material]
        tri_mat_split.append(mats)
        tri_body_split.append(np.full(len(m.triangles), bi))
        origin_split.append(np.stack([np.full(m.triangles.size, bi), m.triangles.reshape(-1)], 1))
        ie = meshmod.interior_edges(m)
        ie = ie[np.argsort(ie[:, 0], kind="stable")]  # joints in the order of their first triangle
        if len(ie):
            ta, ea, tb, eb = (ie[:, k] for k in range(4))
            ta = ta + tri_offset
            tb = tb + tri_offset
            nodes = np.stack([3 * ta + ea, 3 * ta + (ea + 1) % 3, 3 * tb + eb, 3 * tb + (eb + 1) % 3], 1)
            joints.append(np.concatenate([nodes, np.stack([ta, ea, tb, eb], 1)], 1))
            joint_pairs.append(np.stack([mats[ie[:, 0]], mats[ie[:, 2]]], 1))
        tri_offset += len(m.triangles)
    n_split = tri_offset
    n_split_nodes = 3 * n_split
    X_parts = X_split[:]
    origin_parts = origin_split[:]

    cont_nodes, cont_mat, cont_body, rigid_nodes, rigid_body, rigid_mat = [], [], [], [], [], []
    node_offset = n_split_nodes
    rigid_node_sets = []
    for bi in shared:
        body = b._bodies[bi]
        m = body.mesh
        X_parts.append(m.points)
        origin_parts.append(np.stack([np.full(len(m.points), bi), np.arange(len(m.points))], 1))
        tri = m.triangles + node_offset
        if body.rigid:
            rigid_nodes.append(tri)
            rigid_body.append(np.full(len(tri), bi))
            rigid_mat.append(np.asarray(body.materials)[m.material])
            rigid_node_sets.append((bi, np.arange(node_offset, node_offset + len(m.points))))
        else:
            cont_nodes.append(tri)
            cont_mat.append(np.asarray(body.materials)[m.material])
            cont_body.append(np.full(len(tri), bi))
        node_offset += len(m.points)
    n_nodes = node_offset

    cat = _cat
    X = cat(X_parts, (0, 2), np.float64)
    origin = cat(origin_parts, (0, 2), np.int64)
    tri_mat_split = cat(tri_mat_split, (0,), np.int32)
    cont_tri = cat(cont_nodes, (0, 3), np.int32)
    cont_mat = cat(cont_mat, (0,), np.int32)
    rigid_tri = cat(rigid_nodes, (0, 3), np.int32)
    split_tri = np.arange(n_split_nodes, dtype=np.int32).reshape(-1, 3)
    tri_nodes = np.concatenate([split_tri, cont_tri, rigid_tri]).astype(np.int32)
    tri_kind = np.concatenate([np.full(n_split, KIND_SPLIT), np.full(len(cont_tri), KIND_CONTINUOUS),
                               np.full(len(rigid_tri), KIND_RIGID)]).astype(np.int32)
    tri_body = cat(tri_body_split + cont_body + rigid_body, (0,), np.int32)
    # rigid triangles keep their material: it gives their contact properties (no stress is computed)
    tri_material = np.concatenate([tri_mat_split, cont_mat, cat(rigid_mat, (0,), np.int32)]).astype(np.int32)

    # joints: nodes, edges, and the joint on each split triangle's edge
    jt = cat(joints, (0, 8), np.int64)
    joint_nodes = jt[:, :4].astype(np.int32)
    if len(jt):
        if not (np.allclose(X[joint_nodes[:, 0]], X[joint_nodes[:, 3]], rtol=0, atol=0)
                and np.allclose(X[joint_nodes[:, 1]], X[joint_nodes[:, 2]], rtol=0, atol=0)):
            raise MeshError("joint node pairs do not coincide: the mesh is not consistently oriented")
    tri_edge_joint = np.full(n_split_nodes, -1, dtype=np.int32)
    j = np.arange(len(jt))
    tri_edge_joint[3 * jt[:, 4] + jt[:, 5]] = 2 * j  # side A (see step.edge_joint_force)
    tri_edge_joint[3 * jt[:, 6] + jt[:, 7]] = 2 * j + 1  # side B

    # shared nodes: corner CSR of the continuous triangles
    shared_nodes = np.arange(n_split_nodes, n_nodes, dtype=np.int32)
    corner_node = cont_tri.reshape(-1).astype(np.int64) - n_split_nodes
    order = np.argsort(corner_node, kind="stable")
    counts = np.bincount(corner_node, minlength=len(shared_nodes)) if len(corner_node) else np.zeros(len(shared_nodes), np.int64)
    corner_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)

    free = _free_edges(n_split, tri_edge_joint, b, shared)
    topo = dict(X=X, origin=origin, n_split=n_split, tri_nodes=tri_nodes, tri_kind=tri_kind, tri_body=tri_body,
                tri_material=tri_material, tri_edge_joint=tri_edge_joint, joint_nodes=joint_nodes,
                joint_edges=jt[:, 4:8].astype(np.int32), joint_edge=X[joint_nodes[:, 1]] - X[joint_nodes[:, 0]],
                cont_tri=cont_tri, cont_mat=cont_mat, shared_nodes=shared_nodes, corner_start=corner_start,
                corners=order.astype(np.int32), free_edges=free)
    return topo, _TopologyExtras(cat(joint_pairs, (0, 2), np.int64), rigid_node_sets)


def _property_tables(b: ModelBuilder, jpairs: np.ndarray) -> dict:
    """The material table and the joint property table (one row per material pair that meets);
    jpairs: (nj, 2) the material ids of each joint's two triangles."""
    mat = np.zeros((len(b.materials), MAT_COLUMNS))
    for i, m in enumerate(b.materials):
        lam, mu = m.lame(b.plane)
        mat[i, MAT_DENSITY] = m.density
        mat[i, MAT_LAMBDA] = lam
        mat[i, MAT_MU] = mu
        mat[i, MAT_VISCOSITY] = m.viscosity_coefficient

    pair_keys = np.sort(jpairs, axis=1)
    uniq, joint_prop = (np.unique(pair_keys, axis=0, return_inverse=True) if len(jpairs)
                        else (np.zeros((0, 2), np.int64), np.zeros(0, np.int64)))
    jp = np.zeros((len(uniq), JP_COLUMNS))
    for k, (ma, mb) in enumerate(uniq):
        p = b._interfaces.get((int(ma), int(mb))) or JointProperties.between(b.materials[ma], b.materials[mb])
        jp[k] = [0] * JP_COLUMNS
        jp[k, JP_TENSILE] = p.tensile_strength
        jp[k, JP_COHESION] = p.cohesion
        jp[k, JP_TAN_PHI] = p.tan_internal_friction
        jp[k, JP_G1] = p.mode1_energy
        jp[k, JP_G2] = p.mode2_energy
        jp[k, JP_PENALTY] = p.penalty
        jp[k, JP_SOFTENING] = p.softening_factor
        derived_joint_columns(jp[k])
    return dict(mat=mat, joint_prop=joint_prop.reshape(-1).astype(np.int32), joint_props=jp)


def _reference_geometry(topo: dict, mat: np.ndarray) -> dict:
    """Areas, smallest altitudes and lumped masses of the reference configuration."""
    X, tri_nodes, tri_kind = topo["X"], topo["tri_nodes"], topo["tri_kind"]
    n_nodes = len(X)
    P = X[tri_nodes]
    d1 = P[:, 1] - P[:, 0]
    d2 = P[:, 2] - P[:, 0]
    area = 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    lmax = np.sqrt(np.max(np.stack([(d1 ** 2).sum(1), (d2 ** 2).sum(1), ((d2 - d1) ** 2).sum(1)]), axis=0))
    h_min = 2.0 * area / lmax

    rho_tri = mat[topo["tri_material"], MAT_DENSITY]
    mass = np.zeros(n_nodes)
    deformable = tri_kind != KIND_RIGID
    np.add.at(mass, tri_nodes[deformable].reshape(-1), np.repeat((rho_tri * area / 3.0)[deformable], 3))
    # rigid bodies are massless: their motion is prescribed, so their reaction is exactly
    # the contact force on them (what a load cell reads), free of inertia and weight
    h_node = np.full(n_nodes, np.inf)
    np.minimum.at(h_node, tri_nodes.reshape(-1), np.repeat(h_min, 3))
    return dict(tri_area=area, tri_h_min=h_min, mass=mass, h_node=h_node)


def _select(where, body, pts, bodies):
    """Ids of the points (of the bodies `bodies`) that `where` selects, within `body` if given."""
    mask = np.ones(len(pts), bool) if where is None else np.asarray(where(pts), bool).reshape(-1)
    if mask.shape != (len(pts),):
        raise ConfigError("a selection function must return one boolean per point")
    if body is not None:
        mask &= bodies == body
    return np.nonzero(mask)[0]


def _boundary_conditions(b: ModelBuilder, topo: dict, rigid_node_sets) -> tuple[dict, np.ndarray]:
    """Prescribed velocities (rigid bodies and prescribe_velocity) and the split triangles they touch."""
    X, origin, n_split = topo["X"], topo["origin"], topo["n_split"]
    n_nodes = len(X)
    node_bc = np.zeros(n_nodes, np.int32)
    node_bc_vel = np.zeros((n_nodes, 2))
    node_bc_prog = np.zeros(n_nodes, np.int32)
    node_body = origin[:, 0]

    def set_bc(ids, vel, comps, prog):
        if comps & BC_X:
            node_bc_vel[ids, 0] = vel[0]
        if comps & BC_Y:
            node_bc_vel[ids, 1] = vel[1]
        node_bc[ids] |= comps
        node_bc_prog[ids] = prog

    for bi, ids in rigid_node_sets:
        body = b._bodies[bi]
        set_bc(ids, body.velocity, BC_X | BC_Y, body.program)
    for spec in b._velocity_specs:
        ids = _select(spec.where, spec.body, X, node_body)
        if len(ids) == 0:
            raise ConfigError("prescribe_velocity selected no nodes")
        set_bc(ids, spec.value, spec.components, spec.program)
    tri_flags = np.zeros(n_split, np.int32)
    if n_split:
        tri_flags[bc_triangles(node_bc, n_split)] |= TRI_HAS_BC
    return dict(node_bc=node_bc, node_bc_vel=node_bc_vel, node_bc_prog=node_bc_prog), tri_flags


def _loads(b: ModelBuilder, topo: dict) -> tuple[dict, np.ndarray]:
    """Point forces and edge loads, and the split triangles they load."""
    X, origin, n_split = topo["X"], topo["origin"], topo["n_split"]
    tri_nodes, free = topo["tri_nodes"], topo["free_edges"]
    node_body = origin[:, 0]
    load_nodes, load_kind, load_value, load_prog = [], [], [], []
    for spec in b._force_specs:
        ids = _select(spec.where, spec.body, X, node_body)
        if len(ids) == 0:
            raise ConfigError("add_point_force selected no nodes")
        _, inv, cnt = np.unique(origin[ids], axis=0, return_inverse=True, return_counts=True)
        share = 1.0 / cnt[inv.reshape(-1)]
        for i, s in zip(ids, share):
            load_nodes.append((i, -1))
            load_kind.append(LOAD_NODAL)
            load_value.append((spec.value[0] * s, spec.value[1] * s))
            load_prog.append(spec.program)
    if b._edge_specs:
        ea = tri_nodes[free[:, 0], free[:, 1]]
        eb = tri_nodes[free[:, 0], (free[:, 1] + 1) % 3]
        mid = 0.5 * (X[ea] + X[eb])
        for spec in b._edge_specs:
            ids = _select(spec.where, spec.body, mid, topo["tri_body"][free[:, 0]])
            if len(ids) == 0:
                raise ConfigError("edge load selected no free edges")
            for i in ids:
                load_nodes.append((ea[i], eb[i]))
                load_kind.append(spec.kind)
                load_value.append(spec.value)
                load_prog.append(spec.program)

    load_nodes = np.array(load_nodes, np.int32).reshape(-1, 2)
    loaded = np.unique(load_nodes[load_nodes >= 0])
    loaded = loaded[loaded < 3 * n_split]
    tri_flags = np.zeros(n_split, np.int32)
    tri_flags[loaded // 3] |= TRI_HAS_LOAD
    return dict(load_nodes=load_nodes, load_kind=np.array(load_kind, np.int32),
                load_value=np.array(load_value, np.float64).reshape(-1, 2),
                load_prog=np.array(load_prog, np.int32)), tri_flags


def _free_edges(n_split, tri_edge_joint, b, shared):
    """(triangle, local edge) of every edge without a joint: mesh boundaries of all bodies."""
    free = []
    if n_split:
        idx = np.nonzero(tri_edge_joint < 0)[0]
        free.append(np.stack([idx // 3, idx % 3], 1))
    # continuous and rigid bodies: their mesh boundary edges
    t0 = n_split
    for kind in (KIND_CONTINUOUS, KIND_RIGID):
        for bi in shared:
            body = b._bodies[bi]
            if (kind == KIND_RIGID) != body.rigid:
                continue
            be = meshmod.boundary_edges(body.mesh)
            free.append(np.stack([be[:, 0] + t0, be[:, 1]], 1))
            t0 += len(body.mesh.triangles)
    return np.concatenate(free).astype(np.int32) if free else np.zeros((0, 2), np.int32)


class Model:
    """The frozen scene on a device; its host arrays are the typed `layout` (a Layout).

    What a driver may change during a run (the prescribed velocities) is in a Control
    (:meth:`control`), what the steps change in a State (:meth:`state`).
    """

    def __init__(self, layout: Layout, device, precision: str, scalar):
        if not isinstance(layout, Layout):
            raise TypeError(f"Model expects a warpfdem.layout.Layout (ModelBuilder.finalize makes one), not {type(layout).__name__}")
        L = self.layout = layout
        self.device = device
        self.precision = precision
        self.scalar = scalar
        self.vec = wp.types.vector(2, scalar)
        self.plane = L.plane
        self.gravity = L.gravity
        self.materials = L.materials
        self.n_nodes = L.n_nodes
        self.n_triangles = L.n_triangles
        self.n_split = L.n_split
        self.n_continuous = L.n_continuous
        self.n_shared_nodes = L.n_shared_nodes
        self.n_joints = L.n_joints
        self.n_loads = L.n_loads
        # work slots: one per SPLIT_BLOCK split triangles, then one per shared node
        self.n_split_work_slots = split_work_slots(self.n_split)
        self.n_work_slots = self.n_split_work_slots + self.n_shared_nodes
        V, S = self.vec, scalar
        a = lambda x, dt: wp.array(np.ascontiguousarray(x), dtype=dt, device=device)  # noqa: E731
        with wp.ScopedDevice(device):
            self.X = a(L.X, V)
            self.mass = a(L.mass, S)
            self.tri_nodes = a(L.tri_nodes, wp.vec3i)
            self.tri_material = a(L.tri_material, wp.int32)
            self.tri_rigid = a((L.tri_kind == KIND_RIGID).astype(np.int32), wp.int32)
            # split_step's material and flags in one int32 (kernels.step.TRI_MATERIAL_SHIFT)
            self.tri_info = a(L.tri_flags | (L.tri_material[: self.n_split] << TRI_MATERIAL_SHIFT), wp.int32)
            self.tri_edge_joint = a(L.tri_edge_joint, wp.int32)
            self.mat = a(L.mat, material_row(S))
            # (i0, i2) of each joint: i1, i3 are the next nodes round triangles A, B (split layout)
            self.joint_ends = a(np.ascontiguousarray(L.joint_nodes[:, [0, 2]]), wp.vec2i)
            self.joint_edge = a(L.joint_edge.reshape(-1, 2), V)  # reference edge X1 - X0 [m]
            self.joint_prop = a(L.joint_prop, wp.int32)
            self.joint_props = a(L.joint_props.reshape(-1, JP_COLUMNS) if len(L.joint_props) else np.zeros((1, JP_COLUMNS)),
                                 joint_row(S))
            self.cont_tri = a(L.cont_tri, wp.vec3i)
            self.cont_mat = a(L.cont_mat, wp.int32)
            self.shared_nodes = a(L.shared_nodes, wp.int32)
            self.corner_start = a(L.corner_start, wp.int32)
            self.corners = a(L.corners, wp.int32)
            self.shared_mass = a(L.mass[self.n_split * 3:], S)
            self.shared_h = a(L.h_node[self.n_split * 3:], S)
            self.node_bc = a(L.node_bc, wp.int32)
            # node_bc_vel (the prescribed velocities) is not here: it may change during a run, so
            # it lives in a Control (Model.control(); the Solver holds one)
            self.node_bc_prog = a(L.node_bc_prog, wp.int32)
            self.programs = a(L.programs, wp.vec2d)
            self.load_nodes = a(L.load_nodes, wp.vec2i)
            self.load_kind = a(L.load_kind, wp.int32)
            self.load_value = a(L.load_value, V)
            self.load_prog = a(L.load_prog, wp.int32)
        self.deformable_triangles = L.deformable_triangles

    def state(self) -> State:
        """A fresh State at rest in the reference configuration."""
        return State(self)

    def control(self) -> Control:
        """A fresh Control holding the prescribed velocities as built (layout.node_bc_vel)."""
        return Control(self)

    @property
    def host(self):
        raise AttributeError("Model.host (a dict of host arrays) is gone: read the typed Model.layout "
                             "(warpfdem.layout.Layout), e.g. model.layout.X for model.host['X']")

    @property
    def node_bc_vel(self):
        raise AttributeError("Model.node_bc_vel moved to the Control (the Model does not change during a run): "
                             "change solver.control.node_bc_vel, e.g. solver.control.prescribe_velocity(nodes, v)")

    def __repr__(self):
        return (f"Model({self.n_triangles} triangles ({self.n_split} split, {self.n_continuous} continuous), "
                f"{self.n_nodes} nodes, {self.n_joints} joints, {self.precision} on {self.device})")
