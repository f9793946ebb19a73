"""The XDMF view (run.xdmf over datasets in run.h5) read back frame by frame by VTK's
vtkXdmfReader, pyvista and meshio's TimeSeriesReader (and ParaView's three XDMF readers
where pvpython is installed): triangle and crack line-cell counts and field values equal
what was written; one entry per time; a run directory copied elsewhere (run.h5 + run.xdmf
alone) still opens; resumed, killed and xdmf=False runs; units in run.h5; history_frame()."""
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import h5py
import meshio
import numpy as np
import pytest

from warpfdem import Material, ModelBuilder, mesh
from warpfdem.io import RunWriter, mesh_arrays, read_run, write_xdmf, writer_alive
from warpfdem.xdmf import XdmfSeries, cell_fields, von_mises

#: lab-style root attributes (what warpfdem.lab writes through the RunWriter's attrs)
HISTORY_UNITS = {"step": "", "time": "s", "axial_stress": "Pa", "axial_strain": "", "broken": ""}
EVENT_UNITS = {"joint": "", "time": "s", "x": "m"}
SIGN = "lab curves (history, summary): compression positive; fields (run.h5 stress): tension positive"


def strip_model():
    """A 2 x 4-cell breakable strip: 16 split triangles, 20 joints (float32)."""
    b = ModelBuilder(plane="strain")
    b.add_body(mesh.structured_rectangle(0.01, 0.02, 2, 4), b.add_material(Material(damping=0.1)))
    b.fix(lambda X: X[:, 1] < 1e-9, "y")
    return b.finalize("cpu", "float32")


@pytest.fixture(scope="module")
def model():
    return strip_model()


#: the joints' (state, damage) per snapshot: softening first, broken later (state 1 I, 2 II, 3 mixed)
SCHEDULE = [
    {},
    {3: (0, 0.3), 7: (0, 0.6)},
    {3: (1, 1.0), 7: (0, 0.8), 11: (0, 0.1)},
    {3: (1, 1.0), 7: (2, 1.0), 11: (3, 1.0), 15: (0, 0.25)},
    {3: (1, 1.0), 7: (2, 1.0), 11: (3, 1.0), 15: (1, 1.0)},  # the final state, at the time of the one before
]
TIMES = [0.0, 1e-4, 2e-4, 3e-4, 3e-4]
STEPS = [0, 100, 200, 300, 300]


def snapshot_arrays(model, k):
    """The arrays of snapshot k (float32, like the model): u, stress, damage (nj, 3), joint_state, mode_ratio."""
    n, m, nj = model.n_nodes, model.n_triangles, model.n_joints
    rng = np.random.default_rng(k)
    u = (rng.standard_normal((n, 2)) * 1e-5).astype(np.float32)
    stress = (rng.standard_normal((m, 3)) * 1e6).astype(np.float32)
    js = np.zeros(nj, np.int8)
    d = np.zeros((nj, 3), np.float32)
    for j, (state, dmg) in SCHEDULE[k].items():
        js[j] = state
        d[j] = [dmg * 0.5, dmg, dmg * 0.25]  # the largest integration point counts
    return dict(u=u, stress=stress, damage=d, joint_state=js, mode_ratio=np.full(nj, 0.5, np.float32))


def write_run(path, model, k_snapshots=len(SCHEDULE), xdmf=True, close=True):
    w = RunWriter(path, model, dict(history_units=HISTORY_UNITS, crack_event_units=EVENT_UNITS,
                                    sign_convention=SIGN), xdmf=xdmf)
    for k in range(k_snapshots):
        w.append_history(dict(step=STEPS[k], time=TIMES[k], axial_stress=1e6 * k, axial_strain=1e-4 * k,
                              broken=int(sum(s > 0 for s, _ in SCHEDULE[k].values()))))
        a = snapshot_arrays(model, k)
        w.write_snapshot(STEPS[k], TIMES[k], a["u"], a["stress"], a["damage"], a["joint_state"], a["mode_ratio"])
    if close:
        w.close(tables={"crack_events": dict(joint=np.array([3, 7]), time=np.array([2e-4, 3e-4]),
                                             x=np.array([0.001, 0.002]))})
    return w


def expected_frames(model, upto=len(SCHEDULE)):
    """What each listed frame must show: {time: dict(...)}, the latest snapshot at each time."""
    jn = model.layout.joint_nodes
    m = mesh_arrays(model)[0]
    out, broke = {}, {}
    for k in range(upto):
        a = snapshot_arrays(model, k)
        for j, (state, _) in SCHEDULE[k].items():
            if state and j not in broke:
                broke[j] = TIMES[k]
        joints = sorted(SCHEDULE[k])
        snap = dict(stress=a["stress"], damage=a["damage"].max(1), joint_state=a["joint_state"])
        out[TIMES[k]] = dict(
            index=k, u=a["u"], stress=a["stress"], cf=cell_fields(m, snap, "strain"), joints=np.array(joints, int),
            lines=jn[joints, :2] if joints else np.zeros((0, 2), int),
            mode=np.array([SCHEDULE[k][j][0] for j in joints]),
            damage=np.array([SCHEDULE[k][j][1] for j in joints], np.float32),
            break_time=np.array([broke.get(j, np.nan) for j in joints]))
    return out


# ------------------------------------------------------------------------------ VTK
def vtk_frames(path_xdmf):
    """[(time, {block name: vtkUnstructuredGrid})] of every time step, read by vtkXdmfReader."""
    import vtk

    r = vtk.vtkXdmfReader()
    r.SetFileName(str(path_xdmf))
    r.UpdateInformation()
    info = r.GetOutputInformation(0)
    key = vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS()
    times = [info.Get(key, i) for i in range(info.Length(key))]
    out = []
    for t in times:
        r.UpdateTimeStep(t)
        mb = r.GetOutputDataObject(0)
        assert mb.IsA("vtkMultiBlockDataSet"), mb.GetClassName()
        blocks = {}
        for b in range(mb.GetNumberOfBlocks()):
            grid = vtk.vtkUnstructuredGrid()
            grid.DeepCopy(mb.GetBlock(b))
            blocks[mb.GetMetaData(b).Get(vtk.vtkCompositeDataSet.NAME())] = grid
        out.append((t, blocks))
    return out


def vtk_to_numpy(a):
    from vtk.util.numpy_support import vtk_to_numpy as convert

    return convert(a)


def vtk_array(data, name):
    a = data.GetArray(name)
    assert a is not None, f"no array {name!r}"
    return vtk_to_numpy(a)


def check_vtk_frames(path_xdmf, model, expected):
    frames = vtk_frames(path_xdmf)
    assert [t for t, _ in frames] == sorted(expected), "one time step per distinct snapshot time"
    X = model.layout.X
    for t, blocks in frames:
        e = expected[t]
        assert set(blocks) == {"cracks", "triangles"}
        tri = blocks["triangles"]
        assert tri.GetNumberOfCells() == model.n_triangles and tri.GetNumberOfPoints() == model.n_nodes
        assert all(tri.GetCellType(c) == 5 for c in range(tri.GetNumberOfCells()))  # VTK_TRIANGLE
        np.testing.assert_array_equal(vtk_to_numpy(tri.GetPoints().GetData())[:, :2], X)
        cd, pd = tri.GetCellData(), tri.GetPointData()
        for c, name in enumerate(("stress_xx [Pa]", "stress_yy [Pa]", "stress_xy [Pa]")):
            np.testing.assert_array_equal(vtk_array(cd, name), e["stress"][:, c])
        np.testing.assert_allclose(vtk_array(cd, "von_mises [Pa]"), e["cf"]["von_mises"], rtol=1e-6)
        np.testing.assert_array_equal(vtk_array(cd, "max_damage"), e["cf"]["max_damage"].astype(np.float32))
        np.testing.assert_array_equal(vtk_array(cd, "broken_edges"), e["cf"]["broken_edges"])
        np.testing.assert_array_equal(vtk_array(cd, "tri_kind"), model.layout.tri_kind)
        disp = vtk_array(pd, "displacement [m]")
        assert disp.shape == (model.n_nodes, 3) and np.all(disp[:, 2] == 0)
        np.testing.assert_array_equal(disp[:, :2], e["u"])
        cr = blocks["cracks"]
        c = len(e["joints"])
        assert cr.GetNumberOfCells() == c, (t, cr.GetNumberOfCells(), c)
        lines = np.array([[cr.GetCell(i).GetPointId(0), cr.GetCell(i).GetPointId(1)] for i in range(c)]).reshape(c, 2)
        np.testing.assert_array_equal(lines, e["lines"])
        np.testing.assert_array_equal(vtk_array(cr.GetPointData(), "displacement [m]")[:, :2], e["u"])
        if c:
            assert {cr.GetCellType(i) for i in range(c)} == {4}  # VTK_POLY_LINE of 2 points
            ccd = cr.GetCellData()
            np.testing.assert_array_equal(vtk_array(ccd, "joint"), e["joints"])
            np.testing.assert_array_equal(vtk_array(ccd, "mode"), e["mode"])
            np.testing.assert_array_equal(vtk_array(ccd, "damage"), e["damage"])
            np.testing.assert_array_equal(vtk_array(ccd, "break_time [s]"), e["break_time"])
    return frames


def test_vtk_reads_every_frame(tmp_path, model):
    write_run(tmp_path / "run.h5", model)
    expected = expected_frames(model)
    frames = check_vtk_frames(tmp_path / "run.xdmf", model, expected)
    assert len(frames) == 4  # 5 snapshots, the last two at one time
    assert expected[3e-4]["index"] == 4  # the frame at a repeated time shows the latest snapshot
    assert [blocks["cracks"].GetNumberOfCells() for _, blocks in frames] == [0, 2, 3, 4]


def test_pyvista_reads_every_frame(tmp_path, model):
    import pyvista as pv

    write_run(tmp_path / "run.h5", model)
    expected = expected_frames(model)
    reader = pv.XdmfReader(str(tmp_path / "run.xdmf"))
    assert reader.time_values == sorted(expected)
    for t in reader.time_values:
        reader.set_active_time_value(t)
        mb = reader.read()
        e = expected[t]
        assert list(mb.keys()) == ["cracks", "triangles"]
        tri, cr = mb["triangles"], mb["cracks"]
        assert tri.n_cells == model.n_triangles and tri.n_points == model.n_nodes
        np.testing.assert_array_equal(tri.cell_data["stress_yy [Pa]"], e["stress"][:, 1])
        np.testing.assert_array_equal(tri.point_data["displacement [m]"][:, :2], e["u"])
        assert cr.n_cells == len(e["joints"])
        if cr.n_cells:
            np.testing.assert_array_equal(cr.cell_data["mode"], e["mode"])
            np.testing.assert_array_equal(cr.cell_data["break_time [s]"], e["break_time"])
            warped = cr.warp_by_vector("displacement [m]")  # ParaView's Warp By Vector on the cracks
            np.testing.assert_allclose(warped.points[e["lines"][:, 0], :2],
                                       model.layout.X[e["lines"][:, 0]] + e["u"][e["lines"][:, 0]], rtol=1e-6)


def check_meshio(path_xdmf, model, expected):
    with meshio.xdmf.TimeSeriesReader(str(path_xdmf)) as r:
        points, cells = r.read_points_cells()
        np.testing.assert_array_equal(points, model.layout.X)
        assert [c.type for c in cells] == ["triangle"] and len(cells[0].data) == model.n_triangles
        np.testing.assert_array_equal(cells[0].data, model.layout.tri_nodes)
        assert r.num_steps == len(expected)
        for k, t_expected in enumerate(sorted(expected)):
            t, pd, cd = r.read_data(k)
            e = expected[t_expected]
            assert t == t_expected
            np.testing.assert_array_equal(pd["displacement [m]"][:, :2], e["u"])
            for c, name in enumerate(("stress_xx [Pa]", "stress_yy [Pa]", "stress_xy [Pa]")):
                np.testing.assert_array_equal(cd[name][0], e["stress"][:, c])
            np.testing.assert_allclose(cd["von_mises [Pa]"][0], e["cf"]["von_mises"], rtol=1e-6)
            np.testing.assert_array_equal(cd["broken_edges"][0], e["cf"]["broken_edges"])


def test_meshio_time_series_reader(tmp_path, model):
    write_run(tmp_path / "run.h5", model)
    check_meshio(tmp_path / "run.xdmf", model, expected_frames(model))
    with pytest.raises(SystemExit):  # meshio.read of a temporal collection exits, by design
        meshio.read(str(tmp_path / "run.xdmf"))


def test_copied_run_directory_opens(tmp_path, model):
    """run.h5 + run.xdmf alone, copied to another folder (the original removed), open in every reader."""
    src = tmp_path / "a" / "run_dir"
    src.mkdir(parents=True)
    write_run(src / "run.h5", model)
    assert sorted(os.listdir(src)) == ["run.h5", "run.xdmf"]  # no side files
    dst = tmp_path / "b" / "copied"
    dst.mkdir(parents=True)
    for name in ("run.h5", "run.xdmf"):
        shutil.copy(src / name, dst / name)
    shutil.rmtree(tmp_path / "a")
    expected = expected_frames(model)
    check_vtk_frames(dst / "run.xdmf", model, expected)
    check_meshio(dst / "run.xdmf", model, expected)
    # and a copy of the whole directory under another name
    shutil.copytree(dst, tmp_path / "c")
    shutil.rmtree(dst)
    check_meshio(tmp_path / "c" / "run.xdmf", model, expected)


def xdmf_times(path):
    dom = ET.parse(path).getroot().find("Domain")
    return {g.get("Name"): [float(c.find("Time").get("Value")) for c in g] for g in dom.findall("Grid")}


def test_no_time_listed_twice(tmp_path, model):
    write_run(tmp_path / "run.h5", model)
    times = xdmf_times(tmp_path / "run.xdmf")
    assert times == {"cracks": [0.0, 1e-4, 2e-4, 3e-4], "triangles": [0.0, 1e-4, 2e-4, 3e-4]}
    # the writer's own property, whatever its caller does: a time (or index) added again replaces the entry
    s = XdmfSeries(tmp_path / "x.xdmf", tmp_path / "run.h5", (3, 1), dtypes={})
    for i, t in enumerate([0.0, 0.5, 0.5, 1.0, 0.5]):
        s.add(i, t, 10 * i, 0, write=False)
    assert s.listed() == [(0, 0.0, 0), (4, 0.5, 40), (3, 1.0, 30)]
    s.add(3, 2.0, 31, 0, write=False)
    assert s.listed() == [(0, 0.0, 0), (4, 0.5, 40), (3, 2.0, 31)]


def test_write_xdmf_of_a_run_without_the_view(tmp_path, model):
    """xdmf=False (or a run.h5 of an earlier version): write_xdmf adds the frames to run.h5 and writes run.xdmf."""
    write_run(tmp_path / "run.h5", model, xdmf=False)
    assert not (tmp_path / "run.xdmf").exists()
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert "xdmf" not in f
    assert write_xdmf(tmp_path / "run.h5") == str(tmp_path / "run.xdmf")
    expected = expected_frames(model)
    check_vtk_frames(tmp_path / "run.xdmf", model, expected)
    check_meshio(tmp_path / "run.xdmf", model, expected)
    run = read_run(tmp_path / "run.h5")
    assert run.complete and run.n_snapshots == 5  # the run itself is untouched
    # again, with the frames there now: only the XML is written, to another name
    out = write_xdmf(tmp_path / "run.h5", tmp_path / "again.xdmf")
    assert open(out).read() == open(tmp_path / "run.xdmf").read()


def test_resumed_run_lists_kept_and_new_frames(tmp_path, model):
    path = tmp_path / "run.h5"
    w = write_run(path, model, k_snapshots=4, close=False)
    w.close(complete=False)
    # resume after snapshot 2 (as after a kill): snapshots 2.. are cut, then written again
    w = RunWriter(path, model, append=True, keep_snapshots=2, keep_history=2)
    assert xdmf_times(tmp_path / "run.xdmf")["triangles"] == [0.0, 1e-4]
    with h5py.File(path, "r") as f:
        assert len(f["xdmf/b00/s000002"]) == 0  # the cut-off snapshot's frame is emptied
    for k in (2, 3, 4):
        a = snapshot_arrays(model, k)
        w.write_snapshot(STEPS[k], TIMES[k], a["u"], a["stress"], a["damage"], a["joint_state"], a["mode_ratio"])
    w.close()
    check_vtk_frames(tmp_path / "run.xdmf", model, expected_frames(model))  # break_time 2e-4 of joint 3 kept


KILLED_IN_FRAME = textwrap.dedent("""
    import sys, time
    import numpy as np
    import warpfdem.xdmf as xdmf
    from warpfdem.io import RunWriter
    path, n = sys.argv[1], int(sys.argv[2])
    tri = np.arange(3 * 20).reshape(-1, 3)
    X = np.random.default_rng(0).random((len(tri) * 3, 2))
    je = np.stack([np.arange(19), np.zeros(19, int), np.arange(1, 20), np.ones(19, int)], 1)
    jn = np.stack([3 * je[:, 0], 3 * je[:, 0] + 1, 3 * je[:, 2] + 1, 3 * je[:, 2] + 2], 1)
    write_frame = xdmf.write_frame
    def paused(f, i, *args):  # snapshot n's frame created, not flushed; SWMR not yet on
        write_frame(f, i, *args)
        if i == n:
            print("paused", flush=True)
            time.sleep(600)
    xdmf.write_frame = paused
    w = RunWriter(path, dict(points=X, triangles=tri, joint_nodes=jn, joint_edges=je), dict(case="killed"))
    for i in range(n + 1):
        js = (np.arange(19) < i).astype(np.int8)
        w.write_snapshot(i, 1e-6 * i, np.full((len(X), 2), i, np.float32), np.full((len(tri), 3), 1e6 * i),
                         np.full((19, 3), 0.5), js, np.zeros(19))
""")


@pytest.mark.parametrize("n", [3, 8])  # 8: the kill lands in the append that fills a new block
def test_killed_while_creating_a_frame(tmp_path, n):
    path = tmp_path / "run.h5"
    (tmp_path / "w.py").write_text(KILLED_IN_FRAME)
    p = subprocess.Popen([sys.executable, str(tmp_path / "w.py"), str(path), str(n)], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "paused"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert writer_alive(path) is False
    run = read_run(path)  # recovers the non-SWMR write mark
    assert run.n_snapshots == n
    with meshio.xdmf.TimeSeriesReader(str(tmp_path / "run.xdmf")) as r:
        r.read_points_cells()
        assert r.num_steps == n
        for k in range(n):
            t, pd, cd = r.read_data(k)
            assert t == 1e-6 * k and np.all(pd["displacement [m]"][:, :2] == k)
            np.testing.assert_array_equal(cd["stress_xx [Pa]"][0], np.full(20, 1e6 * k))
    counts = [blocks["cracks"].GetNumberOfCells() for _, blocks in vtk_frames(tmp_path / "run.xdmf")]
    assert counts == [19] * n  # damage 0.5 everywhere: every joint, broken or softening, is a line
    # a resumed run makes the spoilt frame again
    w = RunWriter(path, dict(run.mesh, plane=run.plane), append=True)
    w.write_snapshot(n, 1e-6 * n, np.full((60, 2), n, np.float32), np.full((20, 3), 1e6 * n),
                     np.full((19, 3), 0.5), (np.arange(19) < n).astype(np.int8), np.zeros(19))
    w.close()
    frames = vtk_frames(tmp_path / "run.xdmf")
    assert [t for t, _ in frames] == [1e-6 * k for k in range(n + 1)]
    last = frames[-1][1]["triangles"]
    np.testing.assert_array_equal(vtk_array(last.GetCellData(), "stress_xx [Pa]"), np.full(20, 1e6 * n))
    cr = frames[-1][1]["cracks"]
    np.testing.assert_array_equal(vtk_array(cr.GetCellData(), "mode"), [1] * n + [0] * (19 - n))


def test_units_in_run_h5(tmp_path, model):
    write_run(tmp_path / "run.h5", model)
    with h5py.File(tmp_path / "run.h5", "r") as f:
        a = lambda path: {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f[path].attrs.items()}  # noqa
        assert a("mesh/points")["units"] == "m"
        assert a("snapshots/displacement")["units"] == "m" and a("snapshots/time")["units"] == "s"
        st = a("snapshots/stress")
        assert st["units"] == "Pa" and st["sign_convention"] == "tension positive" and st["components"] == "xx, yy, xy"
        assert a("snapshots/damage")["units"] == "" and "Mode I" in a("snapshots/joint_state")["values"]
        for col, unit in HISTORY_UNITS.items():
            assert a(f"history/{col}")["units"] == unit, col
        hg = a("history")
        assert json.loads(hg["units"]) == HISTORY_UNITS and hg["sign_convention"] == SIGN
        assert a("crack_events/time")["units"] == "s" and a("crack_events/x")["units"] == "m"
        assert json.loads(a("crack_events")["units"]) == EVENT_UNITS
        assert json.loads(a("xdmf")["units"])["stress_xx"] == "Pa"
    root = ET.parse(tmp_path / "run.xdmf").getroot().find("Domain")
    info = {i.get("Name"): i.get("Value") for i in root.findall("Information")}
    assert info["sign_convention"] == "stress: tension positive" and json.loads(info["units"])["stress_yy [Pa]"] == "Pa"


def test_history_frame(tmp_path, model):
    write_run(tmp_path / "run.h5", model)
    df = read_run(tmp_path / "run.h5").history_frame()
    assert list(df.columns) == ["step", "time", "axial_stress", "axial_strain", "broken"]
    np.testing.assert_array_equal(df["step"].to_numpy(), STEPS)
    np.testing.assert_array_equal(df["time"].to_numpy(), TIMES)
    np.testing.assert_array_equal(df["axial_stress"].to_numpy(), 1e6 * np.arange(5))
    np.testing.assert_array_equal(df["broken"].to_numpy(), [0, 0, 1, 3, 4])
    assert df["step"].dtype == np.int64 and df["time"].dtype == np.float64
    assert df.attrs["units"] == HISTORY_UNITS and df.attrs["sign_convention"] == SIGN
    # a run that states no units: none claimed
    with RunWriter(tmp_path / "plain.h5", model, xdmf=False) as w:
        w.append_history(dict(step=1, value=0.5))
    df = read_run(tmp_path / "plain.h5").history_frame()
    assert list(df.columns) == ["step", "value"] and df["value"].tolist() == [0.5]
    assert df.attrs["units"] == {} and "sign_convention" not in df.attrs


def test_von_mises_is_the_one_io_exports():
    from warpfdem import io

    assert io.von_mises is von_mises and io.cell_fields is cell_fields


PARAVIEW_CHECK = textwrap.dedent("""
    import json, sys
    from paraview.simple import XDMFReader, Xdmf3ReaderS, Xdmf3ReaderT
    from paraview import servermanager as sm
    from paraview.vtk.numpy_interface import dataset_adapter as dsa
    path = sys.argv[1]
    out = {}
    for name, make in (("XDMF Reader", lambda: XDMFReader(FileNames=[path])),
                       ("Xdmf3ReaderT", lambda: Xdmf3ReaderT(FileName=[path]))):
        rd = make()
        rd.UpdatePipelineInformation()
        frames = []
        for t in rd.TimestepValues:
            rd.UpdatePipeline(t)
            mb = sm.Fetch(rd)
            cr, tri = (dsa.WrapDataObject(mb.GetBlock(b)) for b in (0, 1))
            frames.append(dict(t=t, triangles=int(tri.GetNumberOfCells()), cracks=int(cr.GetNumberOfCells()),
                               syy=[float(v) for v in tri.CellData["stress_yy [Pa]"]],
                               mode=[int(v) for v in cr.CellData["mode"]] if cr.GetNumberOfCells() else []))
        out[name] = frames
    print("RESULT" + json.dumps(out))
""")


@pytest.mark.skipif(shutil.which("pvpython") is None, reason="ParaView's pvpython is not installed")
def test_paraview_readers(tmp_path, model):
    write_run(tmp_path / "run.h5", model)
    (tmp_path / "pv.py").write_text(PARAVIEW_CHECK)
    r = subprocess.run(["pvpython", "--force-offscreen-rendering", str(tmp_path / "pv.py"), str(tmp_path / "run.xdmf")],
                       capture_output=True, text=True, timeout=300)
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    assert line, r.stdout[-2000:] + r.stderr[-2000:]
    assert "Skipping unrecognized array type" not in r.stderr
    expected = expected_frames(model)
    for name, frames in json.loads(line[0][6:]).items():
        assert [f["t"] for f in frames] == sorted(expected), name
        for f in frames:
            e = expected[f["t"]]
            assert f["triangles"] == model.n_triangles and f["cracks"] == len(e["joints"]), (name, f["t"])
            np.testing.assert_array_equal(np.float32(f["syy"]), e["stress"][:, 1])
            assert f["mode"] == e["mode"].tolist(), (name, f["t"])
