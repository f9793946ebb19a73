"""Material and builder input validation: clear errors naming the field, and derived constants."""
import math

import pytest

import warpfdem as wf
from warpfdem import mesh
from warpfdem.materials import SOFTENING_AREA


@pytest.mark.parametrize("field, value, words", [
    ("youngs_modulus", -1e9, "youngs_modulus"),
    ("poisson_ratio", 0.5, "poisson_ratio"),
    ("poisson_ratio", 0.7, "poisson_ratio"),
    ("density", 0.0, "density"),
    ("tensile_strength", float("nan"), "tensile_strength"),
    ("mode1_energy", -5.0, "mode1_energy"),
    ("internal_friction_deg", 95.0, "internal_friction_deg"),
    ("damping", 2.0, "damping"),
    ("softening", "bogus", "softening"),
])
def test_bad_material_names_the_field(field, value, words):
    with pytest.raises(wf.ConfigError, match=words):
        wf.Material(**{field: value})


def test_unknown_material_key_is_rejected():
    with pytest.raises(TypeError, match="youngs"):
        wf.Material(youngs=1e9)


def test_lame_constants():
    """Plane strain lambda = E nu/((1+nu)(1-2nu)); plane stress E nu/(1-nu^2); mu = E/(2(1+nu))."""
    m = wf.Material(youngs_modulus=30e9, poisson_ratio=0.25)
    lam, mu = m.lame("strain")
    assert math.isclose(lam, 12e9, rel_tol=1e-12) and math.isclose(mu, 12e9, rel_tol=1e-12)
    lam_s, _ = m.lame("stress")
    assert math.isclose(lam_s, 30e9 * 0.25 / (1 - 0.0625), rel_tol=1e-12)
    assert math.isclose(m.softening_factor, SOFTENING_AREA)
    assert math.isclose(wf.Material(softening="ygeo").softening_factor, 1 / 3)


def test_builder_errors_name_the_problem():
    b = wf.ModelBuilder()
    with pytest.raises(wf.ConfigError, match="plane"):
        wf.ModelBuilder(plane="axisymmetric")
    with pytest.raises(wf.ConfigError, match="material id 3"):
        b.add_body(mesh.structured_rectangle(1, 1, 1, 1), 3)
    mid = b.add_material(wf.Material())
    with pytest.raises(wf.ConfigError, match="rigid body needs a prescribed velocity"):
        b.add_body(mesh.structured_rectangle(1, 1, 1, 1), mid, rigid=True)
    b.add_body(mesh.structured_rectangle(1, 1, 1, 1), mid)
    b.fix(lambda X: X[:, 0] > 5.0)
    with pytest.raises(wf.ConfigError, match="selected no nodes"):
        b.finalize("cpu")
    with pytest.raises(wf.ConfigError, match="precision"):
        wf.ModelBuilder().finalize("cpu", "float16")


def test_joint_properties_from_the_material_pair():
    """Two materials in one breakable mesh: each joint takes the pair's properties (weaker strength, stiffer penalty)."""
    m = mesh.structured_rectangle(2.0, 1.0, 2, 1, pattern="right")
    m.material[:] = (m.centroids[:, 0] > 1.0).astype(int)  # left cell material 0, right cell 1
    b = wf.ModelBuilder()
    soft = b.add_material(wf.Material(youngs_modulus=10e9, tensile_strength=4e6, cohesion=12e6, mode1_energy=15))
    hard = b.add_material(wf.Material(youngs_modulus=40e9, tensile_strength=8e6, cohesion=30e6, mode1_energy=40))
    b.add_body(m, [soft, hard])
    model = b.finalize("cpu")
    props = model.layout.joint_props[model.layout.joint_prop]
    tri_mat = model.layout.tri_material
    ta, tb = model.layout.joint_edges[:, 0], model.layout.joint_edges[:, 2]
    mixed = tri_mat[ta] != tri_mat[tb]
    assert mixed.sum() == 1 and (~mixed).sum() == 2
    assert props[mixed][0, 0] == 4e6 and props[mixed][0, 1] == 12e6 and props[mixed][0, 3] == 15
    assert props[mixed][0, 5] == 400e9  # default p_f = 10 E of the stiffer side
    both_hard = (tri_mat[ta] == hard) & (tri_mat[tb] == hard)
    assert props[both_hard][0, 0] == 8e6
