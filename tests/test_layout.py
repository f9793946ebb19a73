"""The typed Layout (issue 19): the host arrays of a scene, frozen, with counts the memory estimate reads."""
import dataclasses

import numpy as np
import pytest

import warpfdem as wf
from warpfdem import memory, mesh
from warpfdem.layout import KIND_CONTINUOUS, KIND_RIGID, KIND_SPLIT, Counts, Layout


def _model():
    b = wf.ModelBuilder()
    m = b.add_material(wf.Material())
    b.add_body(mesh.structured_rectangle(0.02, 0.02, 3, 3), m)
    b.add_body(mesh.structured_rectangle(0.02, 0.01, 4, 2, origin=(0.0, 0.021)), m, breakable=False)
    b.add_body(mesh.structured_rectangle(0.03, 0.004, 6, 1, origin=(-0.005, -0.005)), m, rigid=True,
               velocity=(0.0, 0.1))
    b.add_edge_pressure(lambda X: X[:, 1] > 0.0305, 1e6, body=1)
    return b.finalize("cpu", "float64")


def test_layout_counts_agree_with_the_model_and_the_arrays():
    model = _model()
    L = model.layout
    assert isinstance(L, Layout)
    assert (L.n_nodes, L.n_triangles, L.n_split, L.n_continuous, L.n_shared_nodes, L.n_joints, L.n_loads) == (
        model.n_nodes, model.n_triangles, model.n_split, model.n_continuous, model.n_shared_nodes,
        model.n_joints, model.n_loads)
    kinds = np.bincount(L.tri_kind, minlength=3)
    assert (kinds[KIND_SPLIT], kinds[KIND_CONTINUOUS], kinds[KIND_RIGID]) == (L.n_split, L.n_continuous, L.n_rigid)
    assert L.n_split_nodes + L.n_shared_nodes == L.n_nodes and L.n_joints > 0 and L.n_loads > 0
    c = L.counts
    assert isinstance(c, Counts) and c.n_nodes == L.n_nodes and c.n_rigid == L.n_rigid
    assert memory.estimate(L) == memory.estimate(c)
    assert np.array_equal(L.joint_props_of_joint, L.joint_props[L.joint_prop])


def test_layout_is_frozen_and_model_host_is_gone():
    model = _model()
    L = model.layout
    with pytest.raises(dataclasses.FrozenInstanceError):
        L.X = np.zeros((1, 2))
    with pytest.raises(ValueError, match="read-only"):
        L.X[0, 0] = 1.0
    with pytest.raises(AttributeError, match="Model.layout"):
        model.host
    with pytest.raises(TypeError, match="Counts or Layout"):
        memory.estimate({"n_nodes": 3, "n_triangles": 1})
