"""run.h5 / XDMF / history.csv: round trips, the XDMF read back by meshio and VTK, a writer
killed with SIGKILL (between appends: plain h5py opens the file; mid-append: recover() makes
it whole), checksums catching flipped bytes, and a full disk giving a one-line RunFileError."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import meshio
import numpy as np
import pytest

from warpfdem import Material, ModelBuilder, Solver, mesh
from warpfdem.io import (RunFileError, RunWriter, read_history_csv, read_run, recover, status_flags, von_mises,
                         write_history_csv, write_xdmf, writer_alive)


def small_model(precision="float32"):
    """A 2 x 4-cell breakable strip (16 triangles, 20 joints) pulled fast at the top."""
    b = ModelBuilder(plane="strain")
    b.add_body(mesh.structured_rectangle(0.01, 0.02, 2, 4), b.add_material(Material(damping=0.1)))
    b.fix(lambda X: X[:, 1] < 1e-9, "y")
    b.fix(lambda X: (X[:, 1] < 1e-9) & (X[:, 0] < 1e-9), "x")
    b.prescribe_velocity(lambda X: X[:, 1] > 0.02 - 1e-9, (0.0, 2.0), "y")
    return b.finalize("cpu", precision)


def synthetic_mesh():
    """Two split triangles sharing one joint (a unit square cut on its diagonal) plus a rigid one."""
    X = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1], [0, 1.2], [1, 1.2], [0.5, 1.5]], float) * 1e-2
    return dict(points=X, triangles=np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]]), tri_kind=np.array([0, 0, 2]),
                joint_nodes=np.array([[0, 2, 4, 3]]), joint_edges=np.array([[0, 2, 1, 0]]), plane="strain")


def test_round_trip_real_model(tmp_path):
    model = small_model()
    solver = Solver(model)
    state = model.state()
    path = tmp_path / "run.h5"
    written = []
    with RunWriter(path, model, dict(case="unit", material={"E": 30e9, "nu": 0.25}, tags=["a", "b"])) as w:
        for k in range(4):
            solver.step(state, 30)
            w.append_history(dict(step=state.step, time=state.time, broken=int((state.joint_state.numpy() > 0).sum())))
            stress = solver.triangle_fields(state)[0]
            w.write_state(state, stress=stress)
            written.append(dict(u=state.u.numpy().copy(), stress=stress, damage=state.damage.numpy().max(1),
                                js=state.joint_state.numpy(), mr=state.mode_ratio.numpy(), step=state.step,
                                time=state.time))
        assert status_flags(path) == 0  # closed between appends: plain readers open a live run
        with h5py.File(path, "r") as f:
            assert f["snapshots/step"].shape == (4,) and f["history/step"].shape == (4,)
    run = read_run(path)
    assert run.complete and not run.swmr
    assert run.attrs["case"] == "unit" and run.attrs["material"] == {"E": 30e9, "nu": 0.25}
    assert run.attrs["tags"] == ["a", "b"] and run.attrs["plane"] == "strain"
    np.testing.assert_array_equal(run.mesh["points"], model.layout.X)
    np.testing.assert_array_equal(run.mesh["triangles"], model.layout.tri_nodes)
    np.testing.assert_array_equal(run.mesh["joint_edges"], model.layout.joint_edges)
    assert run.n_snapshots == 4
    np.testing.assert_array_equal(run.history["step"], [30, 60, 90, 120])
    assert run.history["step"].dtype == np.int64 and run.history["time"].dtype == np.float64
    for i, ref in enumerate(written):
        s = run.snapshot(i)
        assert s["displacement"].dtype == np.float32  # stored as given (float32 model)
        np.testing.assert_array_equal(s["displacement"], ref["u"])
        np.testing.assert_array_equal(s["stress"], ref["stress"])
        np.testing.assert_array_equal(s["damage"], ref["damage"])
        np.testing.assert_array_equal(s["joint_state"], ref["js"])
        np.testing.assert_array_equal(s["mode_ratio"], ref["mr"])
        assert (s["step"], s["time"]) == (ref["step"], ref["time"])
    assert written[-1]["js"].max() > 0, "the strip should have broken joints by now"
    assert not os.path.exists(str(path) + ".lock")
    with h5py.File(path, "r") as f:  # a plain reader opens a finished run
        assert f["snapshots/displacement"].shape == (4, model.n_nodes, 2)


def test_xdmf_read_by_meshio_and_vtk(tmp_path):
    model = small_model()
    solver, state = Solver(model), model.state()
    path = tmp_path / "run.h5"
    with RunWriter(path, model, history_columns=["t"]) as w:
        for _ in range(3):
            solver.step(state, 40)
            w.append_history(dict(t=state.time))
            w.write_state(state, solver.triangle_fields(state)[0])
    run = read_run(path)
    with meshio.xdmf.TimeSeriesReader(str(tmp_path / "run.xdmf")) as r:
        points, cells = r.read_points_cells()
        assert r.num_steps == 3
        np.testing.assert_array_equal(points, model.layout.X)
        assert cells[0].type == "triangle" and len(cells[0].data) == model.n_triangles
        for k in range(3):
            t, pd, cd = r.read_data(k)
            s, cf = run.snapshot(k), run.cell_fields(k)
            assert t == s["time"]
            np.testing.assert_array_equal(pd["displacement [m]"][:, :2], s["displacement"])
            assert np.all(pd["displacement [m]"][:, 2] == 0)
            for col, name in enumerate(("stress_xx [Pa]", "stress_yy [Pa]", "stress_xy [Pa]")):
                np.testing.assert_array_equal(cd[name][0], s["stress"][:, col])
            np.testing.assert_allclose(cd["von_mises [Pa]"][0], cf["von_mises"])
            np.testing.assert_array_equal(cd["broken_edges"][0], cf["broken_edges"])
    # VTK's XDMF reader (the library behind ParaView's "XDMF Reader")
    import pyvista as pv

    reader = pv.XdmfReader(str(tmp_path / "run.xdmf"))
    assert len(reader.time_values) == 3
    reader.set_active_time_value(reader.time_values[1])
    grid = reader.read()["triangles"]  # beside the "cracks" block (tests/test_xdmf.py)
    assert grid.n_cells == model.n_triangles and grid.n_points == model.n_nodes
    np.testing.assert_array_equal(np.asarray(grid.cell_data["stress_yy [Pa]"]), run.snapshot(1)["stress"][:, 1])
    # regenerated from the h5 alone: same series
    out = write_xdmf(path, tmp_path / "again.xdmf")
    with meshio.xdmf.TimeSeriesReader(out) as r:
        r.read_points_cells()
        assert r.num_steps == 3
        np.testing.assert_array_equal(r.read_data(2)[2]["stress_xy [Pa]"][0], run.snapshot(2)["stress"][:, 2])


def test_cell_fields_and_von_mises():
    s = np.array([[3e6, 1e6, 0.5e6]])
    nu = 0.2
    szz = nu * 4e6
    ref = np.sqrt(0.5 * ((3e6 - 1e6) ** 2 + (1e6 - szz) ** 2 + (szz - 3e6) ** 2) + 3 * 0.25e12)
    np.testing.assert_allclose(von_mises(s, nu, "strain"), [ref])
    np.testing.assert_allclose(von_mises([[1e6, 0, 0]], None, "stress"), [1e6])
    # per-triangle damage / broken counts from the joints on the triangle's edges
    from warpfdem.io import joint_fields_per_triangle, mesh_arrays

    m, _ = mesh_arrays(synthetic_mesh())
    dmax, broken = joint_fields_per_triangle(m, np.array([[0.1, 0.7, 0.3]]), np.array([1]))
    np.testing.assert_array_equal(dmax, [0.7, 0.7, 0.0])
    np.testing.assert_array_equal(broken, [1, 1, 0])


def test_history_columns_fixed_and_csv(tmp_path):
    m = synthetic_mesh()
    with RunWriter(tmp_path / "run.h5", m, xdmf=False) as w:
        w.append_history(dict(step=1, stress=2.5))
        w.append_history(dict(step=2, stress=3.5))
        with pytest.raises(ValueError, match="missing"):
            w.append_history(dict(step=3))
    run = read_run(tmp_path / "run.h5")
    assert run.n_snapshots == 0 and list(run.history) == ["step", "stress"]
    csv_path = write_history_csv(tmp_path / "history.csv", tmp_path / "run.h5")
    back = read_history_csv(csv_path)
    np.testing.assert_array_equal(back["step"], [1, 2])
    np.testing.assert_array_equal(back["stress"], [2.5, 3.5])
    write_history_csv(tmp_path / "rows.csv", [dict(a=1, b=0.5), dict(a=2, b=1.5)])
    np.testing.assert_array_equal(read_history_csv(tmp_path / "rows.csv")["b"], [0.5, 1.5])


def test_batched_history_rows_reach_the_file_at_flush_and_close(tmp_path):
    """flush_seconds > 0: rows wait in memory until flush_history() or close(), then all land in order."""
    m = synthetic_mesh()
    w = RunWriter(tmp_path / "run.h5", m, xdmf=False, flush_seconds=3600.0)
    for k in range(5):
        w.append_history(dict(step=k, stress=0.5 * k))
    assert w.n_history == 5
    with h5py.File(tmp_path / "run.h5", "r") as f:  # the live run is a closed file: plain h5py reads it
        assert "step" not in f["history"]  # nothing written yet
    w.flush_history()
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert len(f["history"]["step"]) == 5
    for k in range(5, 8):
        w.append_history(dict(step=k, stress=0.5 * k))
    w.close()
    run = read_run(tmp_path / "run.h5")
    np.testing.assert_array_equal(run.history["step"], np.arange(8))
    np.testing.assert_allclose(run.history["stress"], 0.5 * np.arange(8))


# ------------------------------------------------------------------------ SIGKILL
WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from warpfdem.io import RunWriter
    path, ready_after, with_history = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
    rng = np.random.default_rng(0)
    n_side = 30  # 2 * 30 * 30 split triangles: big enough for the kill to land mid-write
    tri = np.arange(3 * 2 * n_side * n_side).reshape(-1, 3)
    X = rng.random((len(tri) * 3, 2))
    nj = len(tri)
    je = np.stack([np.arange(nj), np.zeros(nj, int), (np.arange(nj) + 1) % nj, np.ones(nj, int)], 1)
    jn = np.stack([3 * je[:, 0], 3 * je[:, 0] + 1, 3 * je[:, 2] + 1, 3 * je[:, 2] + 2], 1)
    mesh = dict(points=X, triangles=tri, joint_nodes=jn, joint_edges=je, plane="strain")
    w = RunWriter(path, mesh, dict(case="killed"))
    i = 0
    while True:
        u = np.full((len(X), 2), i, np.float32)
        s = np.full((len(tri), 3), 1e6 * i)
        d = np.full((nj, 3), i / (i + 1.0))
        js = (np.arange(nj) < i).astype(np.int8)
        if with_history:
            w.append_history(dict(step=i, time=1e-6 * i, value=float(i)))
        w.write_snapshot(i, 1e-6 * i, u, s, d, js, np.full(nj, 0.5))
        i += 1
        if i == ready_after:
            print("ready", flush=True)
""")


def _kill_writer(tmp_path, ready_after, with_history, delay):
    path = tmp_path / "run.h5"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    p = subprocess.Popen([sys.executable, str(script), str(path), str(ready_after), "1" if with_history else "0"],
                         stdout=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.strip() == "ready", "writer did not start"
        time.sleep(delay)
        if with_history:
            assert writer_alive(path) is True
            live = read_run(path)  # a concurrent reader of a live run (mid-append: SWMR read; else plain)
            assert live.n_snapshots >= ready_after and not live.complete
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    return path


def _check_killed(path, ready_after):
    assert writer_alive(path) is False
    run = read_run(path)  # clears the dead writer's "open for writing" mark
    assert status_flags(path) == 0
    k = run.n_snapshots
    assert k >= ready_after
    assert not run.complete and run.attrs["case"] == "killed"
    np.testing.assert_array_equal(run.steps, np.arange(k))
    for i in (0, k // 2, k - 1):
        s = run.snapshot(i)
        for name in ("displacement", "stress", "damage", "mode_ratio"):
            assert np.isfinite(s[name]).all(), (i, name)
        assert np.all(s["displacement"] == i) and np.all(s["stress"] == 1e6 * i)
        assert s["joint_state"].sum() == min(i, len(s["joint_state"]))
    assert np.isfinite(run.series("displacement")).all()
    with h5py.File(path, "r") as f:  # plain readers open it again
        assert f["snapshots/step"].shape[0] >= k
    # the XDMF of the killed run is valid and lists complete snapshots only
    with meshio.xdmf.TimeSeriesReader(str(path.with_suffix(".xdmf"))) as r:
        r.read_points_cells()
        assert ready_after <= r.num_steps <= k
        t, pd, cd = r.read_data(r.num_steps - 1)
        assert np.isfinite(cd["stress_xx [Pa]"][0]).all()
    return run


def test_sigkill_mid_run_keeps_flushed_snapshots(tmp_path):
    path = _kill_writer(tmp_path, ready_after=5, with_history=True, delay=0.15)
    run = _check_killed(path, 5)
    assert len(run.history["step"]) >= run.n_snapshots
    np.testing.assert_array_equal(run.history["value"], np.arange(len(run.history["value"])))


def test_sigkill_before_swmr_is_recovered(tmp_path):
    # no history rows: the file never enters SWMR mode, HDF5's own lock tells the writer is dead
    path = _kill_writer(tmp_path, ready_after=3, with_history=False, delay=0.1)
    _check_killed(path, 3)


def test_recover_refuses_live_writer(tmp_path):
    m = synthetic_mesh()
    path = tmp_path / "run.h5"
    w = RunWriter(path, m)
    w.append_history(dict(a=1.0))
    w.write_snapshot(0, 0.0, np.zeros((9, 2)), np.zeros((3, 3)), np.zeros((1, 3)), np.zeros(1), np.zeros(1))
    assert writer_alive(path) is True
    assert recover(path) is False  # closed cleanly between appends: no mark to clear
    with h5py.File(path, "r+", libver="latest", locking=False) as f:  # the writer's file as inside an append
        f.swmr_mode = True
        assert status_flags(path) != 0
        with pytest.raises(OSError, match="still be running"):
            recover(path)
    with pytest.raises(OSError, match="another process"):
        RunWriter(path, m)
    w.close(attrs=dict(summary={"peak": 1.5}))
    run = read_run(path)
    assert run.complete and run.attrs["summary"] == {"peak": 1.5} and run.n_snapshots == 1


def test_no_joints_and_frame_indexing(tmp_path):
    """A scene without joints (one continuous triangle) still writes, reads and exports."""
    m = dict(points=np.array([[0, 0], [1, 0], [0, 1.0]]), triangles=np.array([[0, 1, 2]]), tri_kind=np.array([1]))
    with RunWriter(tmp_path / "run.h5", m) as w:
        w.append_history(dict(a=1))
        for k in range(2):
            w.write_snapshot(k, 0.1 * k, np.full((3, 2), k, float), np.full((1, 3), 1e6), np.zeros((1, 3)),
                             np.zeros(1), np.zeros(1))  # state arrays are padded to length 1
    run = read_run(tmp_path / "run.h5")
    assert run.n_snapshots == 2 and run.snapshot(-1)["damage"].shape == (0,)
    assert run.snapshot(-1)["step"] == 1 and run.snapshot(0)["time"] == 0.0
    with pytest.raises(IndexError):
        run.snapshot(2)
    with meshio.xdmf.TimeSeriesReader(str(tmp_path / "run.xdmf")) as r:
        r.read_points_cells()
        assert r.num_steps == 2 and r.read_data(1)[2]["max_damage"][0].tolist() == [0.0]


# ------------------------------------------------------- a killed writer, plain readers
PAUSED_WRITER = textwrap.dedent("""
    import sys, time
    import h5py
    import numpy as np
    from warpfdem.io import RunWriter
    path, n, where = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    tri = np.arange(3 * 50).reshape(-1, 3)
    X = np.random.default_rng(0).random((len(tri) * 3, 2))
    je = np.stack([np.arange(49), np.zeros(49, int), np.arange(1, 50), np.ones(49, int)], 1)
    jn = np.stack([3 * je[:, 0], 3 * je[:, 0] + 1, 3 * je[:, 2] + 1, 3 * je[:, 2] + 2], 1)
    w = RunWriter(path, dict(points=X, triangles=tri, joint_nodes=jn, joint_edges=je), dict(case="killed"),
                  flush_seconds=1e9)
    if where == "mid":  # block inside snapshot n's append, its data written, before its commit marker
        setitem = h5py.Dataset.__setitem__
        def blocking(self, key, value):
            if self.name == "/snapshots/step" and w.n_snapshots == n:
                print("paused", flush=True)
                time.sleep(600)
            return setitem(self, key, value)
        h5py.Dataset.__setitem__ = blocking
    for i in range(n + 1):
        for j in range(3):
            w.append_history(dict(step=3 * i + j, value=0.5 * (3 * i + j)))
        w.flush_history()
        if i == n and where == "between":
            print("paused", flush=True)
            time.sleep(600)
        w.write_snapshot(i, 1e-6 * i, np.full((len(X), 2), i, np.float32), np.full((len(tri), 3), 1e6 * i),
                         np.full((49, 3), 0.5), np.zeros(49), np.zeros(49))
""")


def _kill_paused_writer(tmp_path, n, where):
    path = tmp_path / "run.h5"
    script = tmp_path / "paused_writer.py"
    script.write_text(PAUSED_WRITER)
    p = subprocess.Popen([sys.executable, str(script), str(path), str(n), where], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "paused", "writer did not get to its pause"
        assert writer_alive(path) is True
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert writer_alive(path) is False
    return path


def _check_every_row(f, n):
    """The plain-h5py view of a run killed after n snapshots and n + 1 history batches of 3 rows."""
    assert f.attrs["case"] == "killed" and f.attrs["complete"] == 0
    np.testing.assert_array_equal(f["history/_row"][()], np.arange(3 * (n + 1)))
    np.testing.assert_array_equal(f["history/step"][()], np.arange(3 * (n + 1)))
    np.testing.assert_array_equal(f["history/value"][()], 0.5 * np.arange(3 * (n + 1)))
    np.testing.assert_array_equal(f["snapshots/step"][:n], np.arange(n))
    assert np.all(f["snapshots/displacement"][n - 1] == n - 1)


def test_killed_between_appends_opens_with_plain_h5py(tmp_path):
    """A run killed between appends (where a run spends nearly all its time) is a closed HDF5 file:
    plain h5py opens it as it is, no recovery, every appended row there."""
    path = _kill_paused_writer(tmp_path, 4, "between")
    assert status_flags(path) == 0
    with h5py.File(path, "r") as f:
        _check_every_row(f, 4)
        assert f["snapshots/step"].shape == (4,)
    run = read_run(path)
    assert run.n_snapshots == 4 and len(run.history["step"]) == 15 and not run.complete


def test_killed_mid_append_is_recovered_and_checksummed(tmp_path):
    """Killed inside an append (snapshot 3's data written, not its commit marker): the write mark
    is cleared by recover(), then plain h5py opens it, every earlier row there, and every
    dataset's checksum holds."""
    path = _kill_paused_writer(tmp_path, 3, "mid")
    assert status_flags(path) != 0
    assert recover(path) is True
    datasets = []
    with h5py.File(path, "r") as f:
        _check_every_row(f, 3)
        f.visititems(lambda name, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
        assert len(datasets) >= 8 + 3 + 7
        for d in datasets:  # the XDMF view's virtual datasets read through /snapshots' checksums
            assert d.fletcher32 or d.is_virtual, d.name
            d[()]  # reads through the checksums
    run = read_run(path)
    assert run.n_snapshots == 3 and len(run.history["step"]) == 12
    assert np.all(run.snapshot(-1)["displacement"] == 2)


# ------------------------------------------------------------------------ checksums
def _flip_byte(path, dataset, chunk=0):
    """Flip one bit in the middle of a dataset's stored data (of its chunk `chunk`)."""
    with h5py.File(path, "r") as f:
        d = f[dataset]
        if d.chunks:
            info = d.id.get_chunk_info(chunk)
            at = info.byte_offset + info.size // 2
        else:  # contiguous (files without checksums)
            at = d.id.get_offset() + d.id.get_storage_size() // 2
    with open(path, "r+b") as fh:
        fh.seek(at)
        b = fh.read(1)
        fh.seek(at)
        fh.write(bytes([b[0] ^ 0x10]))


def _small_run(path, n=3):
    with RunWriter(path, synthetic_mesh(), xdmf=False) as w:
        for i in range(n):
            w.append_history(dict(step=i, value=0.25 * i))
            w.write_snapshot(i, 0.1 * i, np.full((9, 2), float(i)), np.full((3, 3), 1e6), np.full((1, 3), 0.5),
                             np.zeros(1), np.zeros(1))


@pytest.mark.parametrize("dataset", ["history/value", "mesh/points"])
def test_flipped_bytes_in_a_dataset_are_detected(tmp_path, dataset):
    path = tmp_path / "run.h5"
    _small_run(path)
    _flip_byte(path, dataset)
    with pytest.raises(RunFileError, match=f"{path}: dataset /{dataset} is corrupt.*checksum"):
        read_run(path)


def test_flipped_bytes_in_a_snapshot_are_detected_when_read(tmp_path):
    path = tmp_path / "run.h5"
    _small_run(path)
    _flip_byte(path, "snapshots/displacement", chunk=1)  # the chunk of snapshot 1
    run = read_run(path)  # mesh and history are intact
    assert np.all(run.snapshot(0)["displacement"] == 0) and np.all(run.snapshot(2)["displacement"] == 2)
    with pytest.raises(RunFileError, match=f"{path}: dataset /snapshots/displacement is corrupt"):
        run.snapshot(1)
    with pytest.raises(RunFileError, match="/snapshots/displacement is corrupt"):
        run.series("displacement")


# ------------------------------------------------------------------------ a full disk
FULL_DISK_WRITER = textwrap.dedent("""
    import json, os, sys
    import numpy as np
    import warpfdem.h5safe as h5safe
    from warpfdem.io import RunFileError, RunWriter, write_history_csv, write_xdmf
    out, how = sys.argv[1], sys.argv[2]
    if how == "hdf5":  # no reservation: HDF5 itself meets the full disk, and must be let go of
        reserve = h5safe._reserve
        h5safe._reserve = lambda path, nbytes, what: reserve(path, 0, what)
    tri = np.arange(3 * 800).reshape(-1, 3)
    X = np.random.default_rng(0).random((len(tri) * 3, 2))
    path = os.path.join(out, "run.h5")
    w = RunWriter(path, dict(points=X, triangles=tri), dict(case="full"), flush_seconds=1e9, xdmf=how != "hdf5")
    k, message = 0, None
    try:
        for i in range(1000):
            for _ in range(7):
                w.append_history(dict(step=k, value=0.5 * k))
                k += 1
            w.flush_history()
            w.write_snapshot(i, 1e-6 * i, np.full((len(X), 2), float(i)), np.full((len(tri), 3), 1e6), np.zeros(0),
                             np.zeros(0), np.zeros(0))
    except RunFileError as err:
        message = str(err)
    flushed, snapshots = w.n_history - len(w._pending), w.n_snapshots
    w.close(attrs=dict(summary={"x": 1}), complete=False)  # after the failure: no write, no crash
    fd = os.open(os.path.join(out, "filler"), os.O_WRONLY | os.O_CREAT)  # whatever room is left
    try:
        while True:
            os.write(fd, bytes(4096))
    except OSError:
        os.close(fd)
    more = []
    for write in (lambda: write_history_csv(os.path.join(out, "history.csv"), [dict(a=1)] * 5000),
                  lambda: write_xdmf(path, os.path.join(out, "again.xdmf"))):
        try:
            write()
        except RunFileError as err:
            more.append(str(err))
    print(json.dumps(dict(message=message, flushed=flushed, snapshots=snapshots, more=more)))
""")


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (Linux, as root); skipped where it cannot be mounted."""
    d = tmp_path / "disk"
    d.mkdir()
    if not sys.platform.startswith("linux") or os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root on Linux")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


@pytest.mark.parametrize("how", ["reserved", "hdf5"])
def test_full_disk_is_one_line_error_keeping_flushed_rows(small_disk, tmp_path, how):
    """ENOSPC while run.h5 (and the XDMF, history.csv) is written: a RunFileError with one line naming
    the file and saying the disk may be full; every row flushed before is readable (plain h5py too),
    the writer closes, no temporary file is left, and the interpreter exits cleanly. "hdf5": without
    the space reservation, so the HDF5 library itself meets the full disk."""
    script = tmp_path / "full_disk_writer.py"
    script.write_text(FULL_DISK_WRITER)
    r = subprocess.run([sys.executable, str(script), str(small_disk), how], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    for bad in ("Traceback", "Segmentation", "Exception ignored"):
        assert bad not in r.stderr, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for msg in [out["message"]] + out["more"]:
        assert msg and "\n" not in msg and "the disk may be full" in msg, msg
        assert msg.startswith(str(small_disk)), msg
    if how == "hdf5":
        assert out["message"].startswith(str(small_disk / "run.h5"))
    assert any("history.csv" in m for m in out["more"]) and any("again" in m for m in out["more"]), out["more"]
    assert out["flushed"] >= 7 and out["snapshots"] >= 1
    path = small_disk / "run.h5"
    assert status_flags(path) == 0 and not (small_disk / "run.h5.lock").exists()
    with h5py.File(path, "r") as f:
        assert f["history/_row"].shape[0] >= out["flushed"]
    run = read_run(path)
    assert len(run.history["step"]) == out["flushed"] and run.n_snapshots == out["snapshots"]
    np.testing.assert_array_equal(run.history["step"], np.arange(out["flushed"]))
    assert np.all(run.snapshot(-1)["displacement"] == out["snapshots"] - 1) and not run.complete
    left = [str(p) for p in small_disk.rglob("*") if p.name.endswith(".tmp")]
    assert not left and not (small_disk / "history.csv").exists()


def test_disk_full_injected_at_the_file_layer(tmp_path, monkeypatch):
    """Without a small disk to fill (any user): ENOSPC from the space reservation and from os.write."""
    import errno

    path = tmp_path / "run.h5"
    w = RunWriter(path, synthetic_mesh(), xdmf=True)
    w.append_history(dict(step=0, value=0.0))
    w.write_snapshot(0, 0.0, np.zeros((9, 2)), np.zeros((3, 3)), np.zeros((1, 3)), np.zeros(1), np.zeros(1))

    def no_room(*args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with monkeypatch.context() as m:
        m.setattr(os, "posix_fallocate", no_room)
        with pytest.raises(RunFileError, match=f"^{path}: history append failed: .*the disk may be full"):
            w.append_history(dict(step=1, value=1.0))
    w.close()
    run = read_run(path)
    assert len(run.history["step"]) == 1 and run.n_snapshots == 1 and status_flags(path) == 0
    write_history_csv(tmp_path / "history.csv", run)
    before = (tmp_path / "history.csv").read_bytes()
    with monkeypatch.context() as m:
        m.setattr(os, "write", no_room)
        with pytest.raises(RunFileError, match="history.csv: .*the disk may be full"):
            write_history_csv(tmp_path / "history.csv", [dict(a=1)])
        with pytest.raises(RunFileError, match="run.xdmf: writing the XDMF file failed: .*the disk may be full"):
            write_xdmf(path)
    assert (tmp_path / "history.csv").read_bytes() == before  # the old file stays whole
    assert not [p for p in tmp_path.rglob("*.tmp")]
