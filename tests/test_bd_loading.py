"""Brazilian disc loading geometries (test.bd_loading): ISRM curved jaws and cushion strips.

Geometry against its definition (the jaw face is the arc of radius 1.5 R touching the disc at
its poles, no disc node inside a jaw, the cushions where the strips are), on a gmsh disc whose
discrete rim is not the circle the jaw was drawn for.
"""
import math

import numpy as np
import pytest

from warpfdem import mesh as meshmod
from warpfdem.errors import ConfigError
from warpfdem.lab import config as labconfig
from warpfdem.lab.specimen import JAW_HALF_WIDTH, Specimen, build_model

BASE = dict(test=dict(kind="bd", diameter=0.05, platen_velocity=0.05),
            mesh=dict(element_size=0.004, seed=3),
            material=dict(density=2200.0, youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6,
                          cohesion=22e6, internal_friction_deg=35.0, fracture_friction_deg=30.0,
                          mode1_energy=30.0, mode2_energy=150.0),
            solver=dict(device="cpu", precision="float64"))


def _cfg(**test):
    data = {k: dict(v) for k, v in BASE.items()}
    data["test"].update(test)
    return labconfig.validate(data)


def _built(**test):
    s = Specimen.from_config(_cfg(**test))
    model, _ = build_model([s])
    X = model.layout.X
    body = model.layout.origin[:, 0]
    return s, X, body


def _rim(s):
    return s.mesh.points[meshmod.boundary_nodes(s.mesh)]


@pytest.mark.parametrize("ratio", [None, 2.0])
def test_jaw_face_is_the_isrm_arc_and_touches_without_overlap(ratio):
    R = 0.025
    s, X, body = _built(bd_loading="jaws", **({"jaw_radius": ratio * R} if ratio else {}))
    Rj = (ratio or labconfig.ISRM_JAW_RADIUS_RATIO) * R
    rim = _rim(s)
    for jaw, sign in ((s.bodies[2], 1.0), (s.bodies[1], -1.0)):
        P = X[body == jaw]
        y = sign * P[:, 1]
        face = P[y < y.max() - 1e-9]  # the face nodes (the back is flat)
        assert len(face) >= 5 and np.isclose(np.ptp(face[:, 0]), 2 * JAW_HALF_WIDTH * R)
        # every face node on one circle of radius Rj whose lowest point is the disc's pole
        fy = sign * face[:, 1]
        shift = fy.max() - R  # >= 0: moved back until no rim node is inside
        assert 0.0 <= shift < 1e-3 * R
        r = np.hypot(face[:, 0], fy - (R + shift - Rj))
        np.testing.assert_allclose(r, Rj, rtol=1e-9)
        # no rim node of the disc inside the jaw, and the jaw touches the rim (to round-off)
        near = np.abs(rim[:, 0]) <= JAW_HALF_WIDTH * R
        order = np.argsort(face[:, 0])
        gap = np.interp(rim[near, 0], face[order, 0], fy[order]) - sign * rim[near, 1]
        assert gap.min() >= -1e-12 and gap.min() < 1e-9 * R


def test_cushion_strips_lie_between_the_platens_and_the_disc():
    D, tc, wc = 0.05, 0.003, 0.012
    s, X, body = _built(bd_loading="cushion", cushion_thickness=tc, cushion_width=wc, cushion_youngs_modulus=2e9)
    assert len(s.bodies) == 5
    spec, bottom, top, c_bot, c_top = s.bodies
    for c, y0 in ((c_bot, -0.5 * D - tc), (c_top, 0.5 * D)):
        P = X[body == c]
        assert np.isclose(P[:, 0].min(), -0.5 * wc) and np.isclose(P[:, 0].max(), 0.5 * wc)
        assert np.isclose(P[:, 1].min(), y0) and np.isclose(P[:, 1].max(), y0 + tc)
    assert np.isclose(X[body == top][:, 1].min(), 0.5 * D + tc)
    assert np.isclose(X[body == bottom][:, 1].max(), -0.5 * D - tc)
    # the strips deform but never break: no joint belongs to them; the disc's joints are its own
    jn = np.asarray(s.model.layout.joint_nodes)
    assert not np.isin(body[jn[:, 0]], (c_bot, c_top)).any()
    assert len(s.joints) > 0


def test_bd_loading_keys_are_validated():
    with pytest.raises(ConfigError, match="test.bd_loading"):
        _cfg(bd_loading="jawz")
    with pytest.raises(ConfigError, match="test.jaw_radius"):
        _cfg(bd_loading="jaws", jaw_radius=0.02)
    data = {k: dict(v) for k, v in BASE.items()}
    data["test"] = dict(kind="ucs", bd_loading="cushion")
    with pytest.raises(ConfigError, match="test.bd_loading"):
        labconfig.validate(data)


@pytest.mark.parametrize("depth_over_w2_8R", [0.2, 0.9, 1.0, 1.7, 6.0])
def test_cushion_indentation_inverts_the_winkler_load(depth_over_w2_8R):
    """cushion_indentation(P) against the load of a Winkler strip under a parabolic disc, integrated
    numerically at a given depth (contact over part of the strip below w^2 / (8 R), all of it above)."""
    from warpfdem.lab.config import cushion_indentation

    R, t, w, E = 0.025, 0.002, 0.01, 1.1e9
    depth = depth_over_w2_8R * w * w / (8.0 * R)
    a = min(math.sqrt(2.0 * R * depth), 0.5 * w)
    x = np.linspace(-a, a, 20001)
    P = np.trapezoid(E / t * np.maximum(depth - x * x / (2.0 * R), 0.0), x)
    assert cushion_indentation(P, R, t, w, E) == pytest.approx(depth, rel=1e-6)


def test_cushion_estimate_adds_both_strips_indentation():
    """The BD peak-strain estimate on cushions: the flat one + 2 x the indentation under P = pi D f_t / 2 / D,
    with the strips' plane-strain modulus; deeper than the strips' mean compression P t / (E w)."""
    config = labconfig
    flat, cush = _cfg(bd_loading="flat"), _cfg(bd_loading="cushion", cushion_youngs_modulus=1e9)
    t, m = cush.test, cush.material
    P, E = 0.5 * math.pi * t.diameter * m.tensile_strength, 1e9 / (1 - config.CUSHION_POISSON ** 2)
    tc, wc = config.CUSHION_THICKNESS * t.diameter, config.CUSHION_WIDTH * t.diameter
    extra = config.estimated_peak_strain(cush) - config.estimated_peak_strain(flat)
    assert extra == pytest.approx(2 * config.cushion_indentation(P, 0.5 * t.diameter, tc, wc, E) / t.diameter,
                                  rel=1e-12)
    assert extra > 1.5 * 2 * P * tc / (E * wc) / t.diameter
