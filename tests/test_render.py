"""Pictures: right size, not blank, broken joints drawn in their mode's colour, rigid bodies
grey; both drawing routes (pyvista off-screen where it works here, matplotlib always)."""
import logging

import numpy as np
import pytest
from PIL import Image

from warpfdem import Material, ModelBuilder, mesh
from warpfdem import render
from warpfdem.io import RunWriter, mesh_arrays, read_run

W, H = 0.01, 0.02
SIZE = (640, 480)


@pytest.fixture(scope="module")
def scene():
    """A 4 x 8-cell breakable specimen under a rigid platen, with a synthetic crack at
    mid-height: joints crossing y = H/2 broken in Mode I, two in Mode II, two mixed."""
    b = ModelBuilder()
    mat = b.add_material(Material())
    b.add_body(mesh.structured_rectangle(W, H, 4, 8), mat)
    b.add_body(mesh.structured_rectangle(W, 0.002, 2, 1, origin=(0.0, H + 0.0005)), mat, rigid=True,
               velocity=(0.0, 0.0))
    model = b.finalize("cpu", "float64")
    m, _ = mesh_arrays(model)
    X = m["points"]
    tri = m["triangles"]
    centroid_y = X[tri].mean(1)[:, 1]
    upper = np.zeros(len(X), bool)
    upper[tri[(centroid_y > H / 2) & (m["tri_kind"] == 0)].reshape(-1)] = True
    u = np.zeros_like(X)
    u[:, 1] = 1e-5 * X[:, 1] / H
    u[upper, 1] += 2e-5  # the crack opening
    je = m["joint_edges"]
    crossing = (centroid_y[je[:, 0]] > H / 2) != (centroid_y[je[:, 2]] > H / 2)
    js = np.where(crossing, 1, 0).astype(np.int8)
    others = np.nonzero(~crossing)[0]
    js[others[:2]] = 2
    js[others[2:4]] = 3
    rng = np.random.default_rng(1)
    stress = rng.normal(0, 3e6, (len(tri), 3))
    stress[m["tri_kind"] == 2] = 0
    damage = np.where(js > 0, 1.0, rng.random(len(js)) * 0.3)
    return dict(mesh=m, u=u, js=js, stress=stress, damage=damage, model=model)


def arrays(scene, broken=True):
    js = scene["js"] if broken else np.zeros_like(scene["js"])
    return dict(scene["mesh"], displacement=scene["u"], stress=scene["stress"], damage=scene["damage"],
                joint_state=js, time=1.5e-4, step=1234, plane="strain")


def load(path):
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def count(img, rgb, tol=40):
    return int((np.abs(img - np.array(rgb) * 255).max(-1) <= tol).sum())


RED, BLUE, GREEN = (1, 0, 0), (0, 0, 1), (0, 0.7, 0)


@pytest.fixture(params=["matplotlib", "pyvista"])
def backend(request):
    if request.param == "pyvista" and render.render_backend() != "pyvista":
        pytest.skip("pyvista cannot render off-screen on this machine (matplotlib fallback is tested)")
    return request.param


def test_fracture_png(tmp_path, scene, backend):
    broken = tmp_path / "broken.png"
    intact = tmp_path / "intact.png"
    render.fracture_png(arrays(scene), broken, field="von_mises", size=SIZE, backend=backend)
    render.fracture_png(arrays(scene, broken=False), intact, field="von_mises", size=SIZE, backend=backend)
    a, b = load(broken), load(intact)
    assert a.shape == (SIZE[1], SIZE[0], 3)
    assert a.std() > 20, "picture looks blank"
    # the broken joints: a crack across the specimen (4 cells wide) in red, a few short blue and green ones
    n_crossing = int((scene["js"] == 1).sum())
    assert n_crossing >= 4
    assert count(a, RED) > count(b, RED) + 150
    assert count(a, BLUE) > count(b, BLUE) + 10
    assert count(a, GREEN, tol=30) > count(b, GREEN, tol=30) + 10
    assert count(a, render.RIGID_COLOR, tol=6) > 500, "the rigid platen is grey"


def test_fields_and_scale(tmp_path, scene):
    run = arrays(scene)
    for field in ("stress_yy", "damage", "displacement", "broken_edges"):
        p = render.fracture_png(run, tmp_path / f"{field}.png", field=field, size=SIZE, backend="matplotlib")
        img = load(p)
        assert img.shape == (SIZE[1], SIZE[0], 3) and img.std() > 20
    with pytest.raises(ValueError, match="unknown field"):
        render.fracture_png(run, tmp_path / "x.png", field="nonsense", backend="matplotlib")
    # auto scale: a round factor giving ~5 % of the size; never below 1
    s = render.auto_deform_scale(scene["mesh"]["points"], scene["u"])
    assert s in {k * 10.0 ** e for k in (1, 2, 5) for e in range(0, 6)}
    assert render.auto_deform_scale(scene["mesh"]["points"], np.zeros_like(scene["u"])) == 1.0


def test_pyvista_failure_falls_back_to_matplotlib(tmp_path, scene, monkeypatch, caplog):
    def broken(*_):
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(render, "_draw_pyvista", broken)
    with caplog.at_level(logging.WARNING, logger="warpfdem.render"):
        p = render.fracture_png(arrays(scene), tmp_path / "f.png", size=SIZE, backend="pyvista")
    assert load(p).shape == (SIZE[1], SIZE[0], 3)
    assert "matplotlib instead" in caplog.text
    monkeypatch.setenv("WARPFDEM_RENDER", "matplotlib")
    monkeypatch.setattr(render, "_backend", None)
    assert render.render_backend() == "matplotlib"
    # (monkeypatch restores the probed backend afterwards)


def test_stress_strain_png(tmp_path):
    e = np.linspace(0, 4e-4, 80)
    s = np.where(e < 2.6e-4, 23e9 * e, 23e9 * 2.6e-4 * np.exp(-(e - 2.6e-4) / 5e-5))
    hist = dict(axial_strain=e, axial_stress=s, lateral_strain=-0.2 * e, broken=(e > 2.6e-4) * 40)
    p = render.stress_strain_png(hist, tmp_path / "ss.png", extra={"E [GPa]": 23.0, "status": "complete"})
    img = load(p)
    assert img.shape == (640, 900, 3) and img.std() > 10
    assert count(img, (0.839, 0.153, 0.157), tol=20) > 30, "peak marker (C3) drawn"
    with pytest.raises(KeyError):
        render.stress_strain_png(dict(a=e), tmp_path / "bad.png")


def test_animation_and_cli_from_run_h5(tmp_path, scene):
    model = scene["model"]
    path = tmp_path / "run.h5"
    nj = model.n_joints
    with RunWriter(path, model, dict(case="render")) as w:
        for k in range(4):
            f = k / 3
            js = np.where(scene["js"] * (f > 0.5) > 0, scene["js"], 0)
            w.append_history(dict(step=k, axial_strain=1e-4 * k, axial_stress=1e6 * k * (3 - k), broken=int((js > 0).sum())))
            w.write_snapshot(k, 1e-5 * k, scene["u"] * f, scene["stress"] * f, scene["damage"][:nj] * f, js,
                             np.zeros(nj))
    run = read_run(path)
    gif = render.animation(run, tmp_path / "evolution.gif", field="damage", size=(320, 240), backend="matplotlib")
    im = Image.open(gif)
    assert im.size == (320, 240) and im.n_frames == 4
    im.seek(3)
    last = np.asarray(im.convert("RGB")).astype(int)
    assert count(last, RED) > 30
    from warpfdem import cli

    out = tmp_path / "pictures"
    out.mkdir()
    assert cli.main(["render", str(path), "--size", "400x300", "--backend", "matplotlib"]) == 0
    assert load(tmp_path / "fracture.png").shape == (300, 400, 3)
    assert cli.main(["render", str(path), "--field", "stress_yy", "--frame", "1", "--backend", "matplotlib",
                     "--size", "400x300", "--out", str(out)]) == 0
    assert (out / "fracture_stress_yy_0001.png").exists()


@pytest.mark.parametrize("argv, words", [
    (["--field", "stres_yy"], "did you mean 'stress_yy'"),
    (["--frame", "7"], "--frame 7: frame 7 out of range"),
    (["--animation", "crack.mp4"], "GIF"),
    (["--out", "picture.jpg"], "a PNG path"),
])
def test_render_bad_arguments_are_one_line_errors(tmp_path, scene, capsys, argv, words):
    from warpfdem import cli

    model = scene["model"]
    path = tmp_path / "run.h5"
    with RunWriter(path, model, dict(case="render")) as w:
        w.write_snapshot(0, 0.0, scene["u"], scene["stress"], scene["damage"][:model.n_joints], scene["js"],
                         np.zeros(model.n_joints))
    assert cli.main(["render", str(path), "--backend", "matplotlib", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("warpfdem: error:") and words in err, err


def test_render_of_a_run_without_snapshots_is_an_error(tmp_path, scene, capsys):
    from warpfdem import cli

    path = tmp_path / "run.h5"
    with RunWriter(path, scene["model"], dict(case="render")) as w:
        w.append_history(dict(step=0, axial_strain=0.0, axial_stress=0.0))
    assert cli.main(["render", str(path)]) == 2
    assert "no snapshots" in capsys.readouterr().err
