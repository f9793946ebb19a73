"""Layout: the host (numpy) arrays of a scene as ModelBuilder lays it out, typed, with their units.

A Model keeps its Layout (``Model.layout``) and uploads what the kernels read; host-side
readers (critical time step, linear system, broad phase set-up, measurements, run files)
read the Layout's attributes. Counts (``Layout.counts``) are what the memory estimate needs.

Node and triangle numbering (chosen for the step kernels):
- split triangles first: triangle t of a breakable body owns nodes 3t, 3t+1, 3t+2;
- then the shared nodes of unbreakable (continuous) and rigid bodies, body after body;
- one 4-node joint per interior edge of a breakable body.

Also here, the tables derived from a Layout that contact reads (:func:`contact_table`,
:func:`joint_face_constants`, :func:`corner_vertices`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from warpfdem.kernels.joints import JP_PENALTY

#: triangle kinds (Layout.tri_kind)
KIND_SPLIT = 0  # a triangle of a breakable body: its own three nodes, joints on its interior edges
KIND_CONTINUOUS = 1  # of an unbreakable body: shared nodes, no joints
KIND_RIGID = 2  # of a rigid body: shared nodes, prescribed velocity, no element forces


@dataclass(frozen=True)
class Counts:
    """The sizes of a scene: what the memory estimate (warpfdem.memory) needs."""

    n_nodes: int
    n_triangles: int
    n_split: int = 0  # split (breakable) triangles: the first n_split of the triangles
    n_continuous: int = 0  # continuous (unbreakable) triangles
    n_shared_nodes: int = 0  # nodes of the continuous and rigid bodies (after the 3 n_split split nodes)
    n_joints: int = 0
    n_loads: int = 0
    n_materials: int = 1
    n_joint_props: int = 1  # rows of the joint property table (one per material pair that meets)
    n_programs: int = 1  # load programmes (programme 0: always 1)
    n_rigid: int = 0  # rigid triangles


def _count(field: str, what: str) -> property:
    """A read-only count: the length of the array `field`."""
    return property(lambda self: len(getattr(self, field)), doc=f"Number of {what} (len({field})).")


@dataclass(frozen=True, eq=False)
class Layout:
    """The whole scene on the host, as laid out by ModelBuilder (numbering: the module docstring).

    n: nodes, m: triangles, ns: split triangles, nc: continuous triangles, nsh: shared
    nodes, nj: joints, nl: loads. Units in brackets; [-] dimensionless, [id] an index.
    Frozen: the fields are not reassigned and the arrays are read-only (they are the Model's
    reference copies; what may change during a run is in a Control, what the steps change in a
    State).
    """

    # --- scene-wide
    plane: str  # "strain" or "stress"
    gravity: tuple  # (gx, gy) [m/s^2]
    materials: list  # the Materials, by material id
    programs: np.ndarray  # (n_programs, 2) float64: start [s], ramp [s] of each load programme
    # --- topology
    X: np.ndarray  # (n, 2) float64: reference coordinates [m]
    origin: np.ndarray  # (n, 2) int64: (body id, mesh point of the body) of each node [id]
    n_split: int  # split triangles: the first n_split triangles and 3 n_split nodes
    tri_nodes: np.ndarray  # (m, 3) int32: nodes of each triangle (counter-clockwise) [id]
    tri_kind: np.ndarray  # (m,) int32: KIND_SPLIT, KIND_CONTINUOUS or KIND_RIGID
    tri_body: np.ndarray  # (m,) int32: body of each triangle [id]
    tri_material: np.ndarray  # (m,) int32: material of each triangle [id] (rigid: its contact properties)
    tri_edge_joint: np.ndarray  # (3 ns,) int32: 2 j (side A) or 2 j + 1 (side B) of the joint on edge 3t+e, else -1
    joint_nodes: np.ndarray  # (nj, 4) int32: i0, i1 (side A), i2, i3 (side B); X[i0] == X[i3], X[i1] == X[i2]
    joint_edges: np.ndarray  # (nj, 4) int32: triangle A, its local edge, triangle B, its local edge [id]
    joint_edge: np.ndarray  # (nj, 2) float64: reference edge X[i1] - X[i0] [m]
    cont_tri: np.ndarray  # (nc, 3) int32: nodes of the continuous triangles [id]
    cont_mat: np.ndarray  # (nc,) int32: their materials [id]
    shared_nodes: np.ndarray  # (nsh,) int32: the shared nodes, 3 ns .. n - 1 [id]
    corner_start: np.ndarray  # (nsh + 1,) int32: CSR start of each shared node's corners in `corners`
    corners: np.ndarray  # (3 nc,) int32: corners 3 c + k of the continuous triangles, by shared node
    free_edges: np.ndarray  # (k, 2) int32: (triangle, local edge) of every edge without a joint
    # --- property tables
    mat: np.ndarray  # (n_materials, MAT_COLUMNS) float64: density [kg/m^3], lambda, mu [Pa], viscosity [Pa s/m]
    joint_prop: np.ndarray  # (nj,) int32: row of joint_props of each joint [id]
    joint_props: np.ndarray  # (n_joint_props, JP_COLUMNS) float64: strengths [Pa], energies [J/m^2], penalty [Pa], ...
    # --- reference geometry and masses
    tri_area: np.ndarray  # (m,) float64: reference area [m^2]
    tri_h_min: np.ndarray  # (m,) float64: smallest altitude [m]
    mass: np.ndarray  # (n,) float64: lumped nodal mass [kg/m] (rigid bodies: 0)
    h_node: np.ndarray  # (n,) float64: smallest altitude of the node's triangles [m]
    tri_flags: np.ndarray  # (ns,) int32: TRI_HAS_BC | TRI_HAS_LOAD of each split triangle
    # --- boundary conditions
    node_bc: np.ndarray  # (n,) int32: BC_X | BC_Y of the prescribed velocity components
    node_bc_vel: np.ndarray  # (n, 2) float64: prescribed velocity as built [m/s] (times the programme amplitude)
    node_bc_prog: np.ndarray  # (n,) int32: load programme of the prescribed velocity [id]
    # --- loads
    load_nodes: np.ndarray  # (nl, 2) int32: the loaded node (LOAD_NODAL, second -1) or the edge's two nodes [id]
    load_kind: np.ndarray  # (nl,) int32: LOAD_NODAL, LOAD_TRACTION or LOAD_PRESSURE
    load_value: np.ndarray  # (nl, 2) float64: force [N/m], traction [Pa] or (pressure [Pa], 0)
    load_prog: np.ndarray  # (nl,) int32: load programme [id]

    def __post_init__(self):
        for f in fields(self):  # the arrays are read-only too: a change in place raises ValueError
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v.flags.writeable = False

    # --- counts (properties: the lengths of the arrays above)
    n_nodes = _count("X", "nodes")
    n_triangles = _count("tri_nodes", "triangles (split, then continuous, then rigid)")
    n_continuous = _count("cont_tri", "continuous (unbreakable) triangles")
    n_shared_nodes = _count("shared_nodes", "nodes of the continuous and rigid bodies")
    n_joints = _count("joint_nodes", "joints")
    n_loads = _count("load_kind", "point forces and edge loads")
    n_materials = _count("mat", "materials")
    n_joint_props = _count("joint_props", "rows of the joint property table")
    n_programs = _count("programs", "load programmes")

    @property
    def n_split_nodes(self) -> int:
        """Nodes of the split triangles (the first 3 n_split nodes)."""
        return 3 * self.n_split

    @property
    def n_rigid(self) -> int:
        """Rigid triangles (the last ones)."""
        return int((self.tri_kind == KIND_RIGID).sum())

    @property
    def counts(self) -> Counts:
        return Counts(n_nodes=self.n_nodes, n_triangles=self.n_triangles, n_split=int(self.n_split),
                      n_continuous=self.n_continuous, n_shared_nodes=self.n_shared_nodes, n_joints=self.n_joints,
                      n_loads=self.n_loads, n_materials=self.n_materials, n_joint_props=self.n_joint_props,
                      n_programs=self.n_programs, n_rigid=self.n_rigid)

    @property
    def deformable_triangles(self) -> np.ndarray:
        """Ids of the triangles that carry stiffness (all but the rigid ones)."""
        return np.nonzero(self.tri_kind != KIND_RIGID)[0]

    @property
    def joint_props_of_joint(self) -> np.ndarray:
        """(nj, JP_COLUMNS) the property row of each joint."""
        return self.joint_props[self.joint_prop]

    def __repr__(self):
        return (f"Layout({self.n_triangles} triangles ({self.n_split} split, {self.n_continuous} continuous, "
                f"{self.n_rigid} rigid), {self.n_nodes} nodes, {self.n_joints} joints, {self.n_loads} loads)")


# ------------------------------------------------------- tables derived for contact

def contact_table(layout: Layout) -> np.ndarray:
    """(n_materials, 3) p_n [Pa], p_t [Pa], tan(phi_f) [-] per material."""
    from warpfdem.kernels.contact_forces import CT_COLUMNS, CT_FRICTION, CT_NORMAL_PENALTY, CT_TANGENTIAL_PENALTY

    t = np.zeros((len(layout.materials), CT_COLUMNS))
    for i, m in enumerate(layout.materials):
        t[i, CT_NORMAL_PENALTY] = m.normal_contact_penalty
        t[i, CT_TANGENTIAL_PENALTY] = m.contact_tangential_penalty
        t[i, CT_FRICTION] = math.tan(math.radians(m.fracture_friction_deg))
    return t


def joint_face_constants(layout: Layout) -> np.ndarray:
    """(n_joints, 3) p_n, p_t [Pa], tan(phi_f) for the contact of each broken joint's two faces.

    The distributed potential pushes two triangles whose shared edge (length L) overlaps
    by d with about p_n 3 d L (1/h_A + 1/h_B) (phi = 3 x distance / altitude near an
    edge, both roles), while the intact joint in compression pushes with p_f d. p_n is
    set so the two agree: without it the faces of a compressed joint that breaks would
    be pushed apart up to 12x harder than the joint held them, creating energy. p_t
    keeps its ratio to p_n; the friction angle is the pair's (weaker) phi_f.
    """
    from warpfdem.kernels.contact_forces import CT_FRICTION, CT_NORMAL_PENALTY, CT_TANGENTIAL_PENALTY

    je = layout.joint_edges
    if len(je) == 0:
        return np.zeros((0, 3))
    X = layout.X
    jn = layout.joint_nodes
    L = np.linalg.norm(X[jn[:, 1]] - X[jn[:, 0]], axis=1)
    area = layout.tri_area
    alt_a = 2.0 * area[je[:, 0]] / L
    alt_b = 2.0 * area[je[:, 2]] / L
    pf = layout.joint_props[layout.joint_prop, JP_PENALTY]
    pn = pf / (3.0 * L * (1.0 / alt_a + 1.0 / alt_b))
    table = contact_table(layout)
    ma, mb = layout.tri_material[je[:, 0]], layout.tri_material[je[:, 2]]
    ratio = np.maximum(table[ma, CT_TANGENTIAL_PENALTY] / table[ma, CT_NORMAL_PENALTY],
                       table[mb, CT_TANGENTIAL_PENALTY] / table[mb, CT_NORMAL_PENALTY])
    mu = np.minimum(table[ma, CT_FRICTION], table[mb, CT_FRICTION])
    return np.stack([pn, pn * ratio, mu], 1)


def corner_vertices(layout: Layout) -> np.ndarray:
    """(n_triangles, 3) int32: the mesh vertex (unique over bodies) at each corner of a split
    triangle, -1 for continuous and rigid triangles (contact.bonded reads it)."""
    out = np.full((layout.n_triangles, 3), -1, np.int32)
    ns = layout.n_split
    if ns:
        org = layout.origin[: 3 * ns]
        _, vertex = np.unique(org, axis=0, return_inverse=True)
        out[:ns] = vertex.reshape(ns, 3)
    return out
