"""The linearised discrete system (host side, scipy): stiffness, mass, static solves.

An independent route to what the explicit solver should converge to: the small-strain
stiffness of every CST (A B^T C B) plus every intact joint at its initial penalty
stiffness p_f/h in both directions (Simpson-integrated: the relative displacements
d1, d2 of the two node pairs see the matrix (p_f/6) [[2, 1], [1, 2]]). Used for the
elastic prediction of a jointed mesh (the input E, nu and p_f give E_eff, nu_eff by
one static solve, which the calibration's elastic step uses too) and in the tests of
the stable time step (exact largest eigenvalue).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpfdem.kernels.joints import JP_PENALTY

from .layout import KIND_RIGID
from .timestep import element_matrices


def stiffness(model) -> sp.csr_matrix:
    """Linearised stiffness (2n x 2n) [N/m per m] of the model in its reference state."""
    layout = model.layout
    n = len(layout.X)
    tri = np.nonzero(layout.tri_kind != KIND_RIGID)[0]
    K_e, _, nodes = element_matrices(layout, tri)
    dofs = np.stack([2 * nodes, 2 * nodes + 1], -1).reshape(len(nodes), 6)
    rows = np.repeat(dofs, 6, axis=1).reshape(-1)
    cols = np.tile(dofs, (1, 6)).reshape(-1)
    vals = K_e.reshape(-1)
    jn = layout.joint_nodes
    if len(jn):
        pf = layout.joint_props[layout.joint_prop, JP_PENALTY]
        # d = T u with d1 = u0 - u3, d2 = u1 - u2 (per component); K_j = T^T W T
        T = np.array([[1, 0, 0, -1], [0, 1, -1, 0]], float)
        W = np.array([[2, 1], [1, 2]], float) / 6.0
        Kj = T.T @ W @ T  # 4x4 over the joint's nodes, per component
        for c in (0, 1):
            d = 2 * jn + c
            rows = np.concatenate([rows, np.repeat(d, 4, axis=1).reshape(-1)])
            cols = np.concatenate([cols, np.tile(d, (1, 4)).reshape(-1)])
            vals = np.concatenate([vals, (pf[:, None, None] * Kj[None]).reshape(-1)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(2 * n, 2 * n))


def mass_vector(model) -> np.ndarray:
    """Lumped mass per degree of freedom (2n,) [kg/m]."""
    return np.repeat(model.layout.mass, 2)


def max_frequency(model) -> float:
    """Largest circular frequency omega_max [rad/s] of M^-1 K (linearised, undamped)."""
    K = stiffness(model)
    m = mass_vector(model)
    s = 1.0 / np.sqrt(m)
    A = sp.diags(s) @ K @ sp.diags(s)
    lam = spla.eigsh(A, k=1, which="LA", return_eigenvectors=False, tol=1e-10)[0]
    return float(np.sqrt(lam))


def fixed_dofs(model) -> dict[int, float]:
    """{dof: 0.0} for every velocity component the model prescribes (its supports, held still)."""
    bc = model.layout.node_bc
    out = {}
    for n in np.nonzero(bc)[0]:
        if bc[n] & 1:
            out[2 * int(n)] = 0.0
        if bc[n] & 2:
            out[2 * int(n) + 1] = 0.0
    return out


def static_solve(model, prescribed: dict[int, float], forces: np.ndarray | None = None) -> np.ndarray:
    """Displacements (n, 2) [m] of the linear static problem K u = f with prescribed dofs.

    prescribed: {dof index: displacement [m]}; forces: (n, 2) applied nodal forces [N/m].
    """
    K = stiffness(model)
    ndof = K.shape[0]
    f = np.zeros(ndof) if forces is None else np.asarray(forces, float).reshape(-1).copy()
    fixed = np.array(sorted(prescribed), dtype=np.int64)
    up = np.array([prescribed[d] for d in fixed])
    free = np.setdiff1d(np.arange(ndof), fixed)
    u = np.zeros(ndof)
    u[fixed] = up
    rhs = f[free] - K[free][:, fixed] @ up
    u[free] = spla.spsolve(K[free][:, free].tocsc(), rhs)
    return u.reshape(-1, 2)


def edge_load_forces(model) -> np.ndarray:
    """Nodal forces (n, 2) [N/m] of the model's loads at full amplitude (pressures on the reference edges)."""
    from warpfdem.kernels.step import LOAD_NODAL, LOAD_TRACTION

    layout = model.layout
    f = np.zeros((len(layout.X), 2))
    X = layout.X
    for (a, b), kind, val in zip(layout.load_nodes, layout.load_kind, layout.load_value):
        if kind == LOAD_NODAL:
            f[a] += val
        elif kind == LOAD_TRACTION:
            half = 0.5 * np.linalg.norm(X[b] - X[a]) * val
            f[a] += half
            f[b] += half
        else:  # follower pressure, linearised: normal to the reference edge
            e = X[b] - X[a]
            half = -0.5 * val[0] * np.array([e[1], -e[0]])
            f[a] += half
            f[b] += half
    return f
