"""Stable time step of the explicit scheme.

For lumped masses the largest eigenvalue of M^-1 K is bounded by Gershgorin's theorem:
omega_max^2 <= max_i sum_j |K_ij| / m_i. We bound the row sums element by element
(CST stiffness A B^T C B at the reference configuration; a joint adds its penalty p_f
to each of its 4 nodes' rows, because its Simpson-integrated normal and tangential
springs of stiffness p_f/h give the isotropic node block (p_f h/6) [2 1 -1 -2]); a
free edge that may touch adds its contact spring (see `critical_time_step`).
With the element viscous stress (damping ratio xi of the node's highest mode) the
central-difference limit is dt = 2/omega (sqrt(1 + xi^2) - xi).
The result is a guaranteed bound for the linearised undamaged system; the safety
factor covers geometric and compressive stiffening (chosen by tests/test_stability.py).
"""
from __future__ import annotations

import numpy as np

from warpfdem.kernels.cst import MAT_LAMBDA, MAT_MU, MAT_VISCOSITY
from warpfdem.kernels.joints import JP_PENALTY

from .layout import KIND_RIGID, Layout

#: Default fraction of the critical step (see tests/test_stability.py for how it was chosen).
DEFAULT_SAFETY = 0.8


def strain_displacement(P: np.ndarray):
    """B matrices (m, 3, 6) and areas (m,) of triangles with vertex coordinates P (m, 3, 2)."""
    x, y = P[..., 0], P[..., 1]
    area = 0.5 * ((x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0]))
    b = np.stack([y[:, 1] - y[:, 2], y[:, 2] - y[:, 0], y[:, 0] - y[:, 1]], 1) / (2 * area[:, None])
    c = np.stack([x[:, 2] - x[:, 1], x[:, 0] - x[:, 2], x[:, 1] - x[:, 0]], 1) / (2 * area[:, None])
    B = np.zeros((len(P), 3, 6))
    B[:, 0, 0::2] = b
    B[:, 1, 1::2] = c
    B[:, 2, 0::2] = c
    B[:, 2, 1::2] = b
    return B, area


def element_matrices(layout: Layout, tri: np.ndarray):
    """Linear CST stiffness K_e and viscous C_e (m, 6, 6) of the given triangles."""
    X = layout.X
    nodes = layout.tri_nodes[tri]
    mat = layout.mat[layout.tri_material[tri]]
    B, area = strain_displacement(X[nodes])
    lam, mu = mat[:, MAT_LAMBDA], mat[:, MAT_MU]
    D = np.zeros((len(tri), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = lam + 2 * mu
    D[:, 0, 1] = D[:, 1, 0] = lam
    D[:, 2, 2] = mu
    K = area[:, None, None] * np.einsum("mki,mkl,mlj->mij", B, D, B)
    eta = mat[:, MAT_VISCOSITY] * layout.tri_h_min[tri]
    Dv = np.zeros_like(D)
    Dv[:, 0, 0] = Dv[:, 1, 1] = 1.0
    Dv[:, 2, 2] = 0.5
    C = (area * eta)[:, None, None] * np.einsum("mki,mkl,mlj->mij", B, Dv, B)
    return K, C, nodes


def critical_time_step(layout: Layout, contact_penalty: float = 0.0, chunk: int = 200_000):
    """(dt_crit [s], index of the limiting node) of the linearised system."""
    n = len(layout.X)
    rk = np.zeros(2 * n)
    rc = np.zeros(2 * n)
    tri = np.nonzero(layout.tri_kind != KIND_RIGID)[0]  # rigid triangles carry no stiffness
    for s in range(0, len(tri), chunk):
        K, C, nodes = element_matrices(layout, tri[s:s + chunk])
        dofs = np.stack([2 * nodes, 2 * nodes + 1], -1).reshape(len(nodes), 6)
        np.add.at(rk, dofs.reshape(-1), np.abs(K).sum(2).reshape(-1))
        np.add.at(rc, dofs.reshape(-1), np.abs(C).sum(2).reshape(-1))
    jn = layout.joint_nodes
    if len(jn):
        pf = layout.joint_props[layout.joint_prop, JP_PENALTY]
        for k in range(4):
            np.add.at(rk, 2 * jn[:, k], pf)
            np.add.at(rk, 2 * jn[:, k] + 1, pf)
    if contact_penalty > 0:
        # an edge of length L sunk d into a triangle of altitude h feels ~ p_n L (3 d / h):
        # a spring of 3 p_n L / h, shared by the edge's two nodes (h: the smaller altitude
        # at either end, the stiffest partner it can meet being of its own size)
        # every edge that is or may become free: mesh boundaries and both faces of each joint
        je = layout.joint_edges
        fe = np.concatenate([layout.free_edges, je[:, 0:2], je[:, 2:4]])
        tn = layout.tri_nodes
        a = tn[fe[:, 0], fe[:, 1]]
        b = tn[fe[:, 0], (fe[:, 1] + 1) % 3]
        L = np.linalg.norm(layout.X[b] - layout.X[a], axis=1)
        h = np.minimum(layout.h_node[a], layout.h_node[b])
        k_edge = 3.0 * contact_penalty * L / h
        for nd in (a, b):
            np.add.at(rk, 2 * nd, k_edge)
            np.add.at(rk, 2 * nd + 1, k_edge)
    m = np.repeat(layout.mass, 2)
    m = np.where(m > 0, m, np.inf)  # massless (rigid, prescribed) nodes do not integrate
    w2 = rk / m
    c = 0.5 * rc / m
    with np.errstate(divide="ignore", invalid="ignore"):
        dt = np.where(w2 > 0, 2.0 * (np.sqrt(w2 + c * c) - c) / w2, np.inf)
    i = int(np.argmin(dt))
    return float(dt[i]), i // 2
