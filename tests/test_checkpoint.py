"""Checkpoint and resume (issue 7): a resumed run equals the uninterrupted one; a killed run resumes.

(a) direct: run N steps, checkpoint, run M more (A) / fresh scene, solver, state, load,
    run M (B): bit-identical on the CPU, with contact, broken joints and slip history;
    dropping the friction history from the checkpoint changes the result (it matters).
(b) CLI: `warpfdem run` SIGKILLed after a checkpoint, then `warpfdem run --resume DIR`:
    its history, snapshots and peak equal an uninterrupted run's (CPU, bit-identical).
(c) repeatability: two runs of one config give identical histories and summaries on the
    CPU, and checkpointing does not change the result.
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import warpfdem as wf
from warpfdem import checkpoint, lab
from warpfdem.lab import files
from warpfdem.errors import ConfigError
from warpfdem.io import RunFileError, RunWriter, read_run, read_history_csv

MORTAR = dict(density=2200.0, youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6, cohesion=22e6,
              internal_friction_deg=35.0, fracture_friction_deg=30.0, mode1_energy=30.0, mode2_energy=150.0,
              damping=0.1)


def ucs_data(device="cpu", precision="float32", velocity=0.1, **output):
    """A small UCS run: 20 x 40 mm, element size 5 mm (110 triangles, 122 joints)."""
    out = dict(pictures=False, progress=False, snapshots=5, history_points=40, checkpoint_every=5)
    out.update(output)
    return {"test": dict(kind="ucs", width=0.02, height=0.04, platen_velocity=velocity, platen_friction_deg=5.0),
            "mesh": dict(element_size=0.005, seed=1), "material": dict(MORTAR),
            "solver": dict(device=device, precision=precision), "output": out}


def dynamic_arrays(solver, state):
    c = solver.contact
    out = {k: getattr(state, k).numpy().copy() for k in ("u", "v", "damage", "joint_state", "mode_ratio", "work",
                                                         "reaction", "clock_time", "clock_step")}
    if c is not None:
        out.update(slip=c.slip.numpy().copy(), joint_slip=c.joint_slip.numpy().copy(),
                   friction_work=c.friction_work.numpy().copy(), couples=c.bp.couple_list.numpy().copy(),
                   count=c.bp.count.numpy().copy())
    return out


def assert_same(a, b, exact):
    assert a.keys() == b.keys()
    for k in a:
        if exact:
            assert np.array_equal(a[k], b[k]), f"{k} differs after resume"
        elif k not in ("couples", "count"):  # CUDA: couple order is not deterministic
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-9 * max(1.0, float(np.abs(a[k]).max())),
                                       err_msg=k)


def _scene(cfg, contact=True):
    scene = lab.build_specimen(cfg)
    solver = wf.Solver(scene.model, contact=contact)
    return scene, solver, scene.model.state()


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_resume_equals_uninterrupted_with_contact_and_broken_joints(device, precision, tmp_path):
    # platens at 0.4 m/s: joints break by step ~5000 (24 broken, broken faces sliding)
    cfg = lab.validate_config(ucs_data(device, precision, velocity=0.4))
    N, M = 5500, 1500
    _, sol, st = _scene(cfg)
    sol.run(st, N, interval=500)
    js = st.joint_state.numpy().copy()  # on the CPU numpy() is a view
    assert (js > 0).sum() >= 5, "no joints broke before the checkpoint: the test would not exercise them"
    assert np.any(sol.contact.joint_slip.numpy() != 0), "no broken-joint slip history at the checkpoint"
    assert np.any(sol.contact.slip.numpy() != 0), "no couple slip history at the checkpoint"
    path = checkpoint.save(tmp_path / "ck.npz", sol, st, dict(note="here", rows=[dict(a=1.5, b=2)]))
    assert sorted(os.listdir(tmp_path)) == ["ck.npz"]  # the temporary file is gone
    sol.run(st, M, interval=500)
    A = dynamic_arrays(sol, st)
    assert (A["joint_state"] > 0).sum() > (js > 0).sum(), "no joint broke after the checkpoint"

    # a fresh scene, solver (another couple capacity: re-allocated on load) and state
    scene, sol2, st2 = _scene(cfg, contact=dict(capacity=64))
    extra = checkpoint.load(path, sol2, st2)
    assert extra == dict(note="here", rows=[dict(a=1.5, b=2)])
    assert st2.step == N and sol2.contact.bp.capacity == sol.contact.bp.capacity
    sol2.run(st2, M, interval=500)
    B = dynamic_arrays(sol2, st2)
    assert_same(A, B, exact=not scene.model.device.is_cuda)

    # a checkpoint that kept the friction work in one slot (before FRICTION_SLOTS) loads with the same total
    z = dict(np.load(path))
    total = float(z["contact.friction_work"].sum())
    assert total > 0.0, "no friction work at the checkpoint: the slot conversion would not be exercised"
    z["contact.friction_work"] = np.array([total])
    np.savez(tmp_path / "one_slot.npz", **z)
    _, sol4, st4 = _scene(cfg)
    checkpoint.load(tmp_path / "one_slot.npz", sol4, st4)
    assert sol4.contact.friction_dissipation() == total

    # one with a work slot per split triangle (before the slots of SPLIT_BLOCK triangles)
    # loads with the same four totals
    m = scene.model
    w = z["state.work"]
    assert w.shape == (m.n_work_slots, 4) and np.any(w[: m.n_split_work_slots]) and np.any(w[m.n_split_work_slots:])
    old = np.zeros((m.n_split + m.n_shared_nodes, 4))
    old[: m.n_split_work_slots] = w[: m.n_split_work_slots]
    old[m.n_split:] = w[m.n_split_work_slots:]
    z["state.work"] = old
    np.savez(tmp_path / "slot_per_triangle.npz", **z)
    _, sol5, st5 = _scene(cfg)
    checkpoint.load(tmp_path / "slot_per_triangle.npz", sol5, st5)
    np.testing.assert_allclose(st5.work.numpy().sum(axis=0), w.sum(axis=0), rtol=1e-14)

    # control: the same without the friction history gives another result
    _, sol3, st3 = _scene(cfg)
    checkpoint.load(path, sol3, st3)
    sol3.contact.slip.zero_()
    sol3.contact.joint_slip.zero_()
    sol3.run(st3, M, interval=500)
    C = dynamic_arrays(sol3, st3)
    assert not np.array_equal(A["u"], C["u"]), "the slip history made no difference"


def test_resume_without_contact_and_wrong_scene(tmp_path):
    cfg = lab.validate_config(ucs_data(velocity=0.4))
    _, sol, st = _scene(cfg, contact=False)
    sol.run(st, 300, interval=100)
    path = checkpoint.save(tmp_path / "ck.npz", sol, st)
    sol.run(st, 200, interval=100)
    _, sol2, st2 = _scene(cfg, contact=False)
    assert checkpoint.load(path, sol2, st2) == {}
    sol2.run(st2, 200, interval=100)
    assert_same(dynamic_arrays(sol, st), dynamic_arrays(sol2, st2), exact=True)
    # with contact, or another mesh: refused, naming why
    _, sol3, st3 = _scene(cfg, contact=True)
    with pytest.raises(ConfigError, match="without contact"):
        checkpoint.load(path, sol3, st3)
    other = lab.validate_config(dict(ucs_data(velocity=0.4), mesh=dict(element_size=0.005, seed=2)))
    _, sol4, st4 = _scene(other, contact=False)
    with pytest.raises(ConfigError, match="another scene"):
        checkpoint.load(path, sol4, st4)
    with pytest.raises(ConfigError, match="does not exist"):
        checkpoint.load(tmp_path / "none.npz", sol2, st2)


def test_checkpoint_holds_the_control_and_refuses_the_old_format(tmp_path):
    """The Control (what a driver changes during a run: a batch stops a finished specimen's platens)
    is part of the checkpoint; a format-1 checkpoint (fixed field lists) is refused by name."""
    cfg = lab.validate_config(ucs_data(velocity=0.4))
    scene, sol, st = _scene(cfg, contact=False)
    sol.run(st, 200, interval=100)
    top = scene.top_nodes
    sol.control.prescribe_velocity(top, 0.0)  # the top platen stops
    path = checkpoint.save(tmp_path / "ck.npz", sol, st)
    sol.run(st, 200, interval=100)
    _, sol2, st2 = _scene(cfg, contact=False)
    assert np.any(sol2.control.node_bc_vel.numpy()[top] != 0)
    checkpoint.load(path, sol2, st2)
    assert np.all(sol2.control.node_bc_vel.numpy()[top] == 0)
    sol2.run(st2, 200, interval=100)
    assert_same(dynamic_arrays(sol, st), dynamic_arrays(sol2, st2), exact=True)

    z = dict(np.load(path))
    meta = json.loads(str(z["meta"][()]))
    z["meta"] = np.array(json.dumps(dict(meta, format_version=1)))
    np.savez(tmp_path / "v1.npz", **z)
    with pytest.raises(ConfigError, match="format 1, from an older warpfdem"):
        checkpoint.load(tmp_path / "v1.npz", sol2, st2)


def test_run_writer_append_cuts_back_and_continues(tmp_path):
    mesh = dict(points=np.zeros((6, 2)), triangles=np.arange(6).reshape(2, 3), plane="strain",
                joint_nodes=np.array([[0, 1, 4, 3]]), joint_edges=np.array([[0, 0, 1, 0]]))
    path = tmp_path / "run.h5"

    def snap(w, i):
        w.write_snapshot(i, 0.1 * i, np.full((6, 2), i, np.float32), np.full((2, 3), i), np.full((1, 3), 0.1 * i),
                         np.zeros(1), np.zeros(1))

    w = RunWriter(path, mesh, dict(case="a"))
    for i in range(5):
        w.append_history(dict(step=i, x=0.5 * i))
        if i % 2 == 0:
            snap(w, i)
    w.f.close()  # ended without close(): complete stays 0
    w._release_lock()
    w._closed = True
    w = RunWriter(path, mesh, dict(case="b"), append=True, keep_history=3, keep_snapshots=1)
    assert (w.n_history, w.n_snapshots) == (3, 1)
    for i in range(3, 6):
        w.append_history(dict(step=i, x=0.5 * i))
    snap(w, 5)
    with pytest.raises(RunFileError, match="another process"):
        RunWriter(path, mesh, append=True)
    w.close(attrs=dict(summary={"ok": 1}))
    run = read_run(path)
    np.testing.assert_array_equal(run.history["step"], np.arange(6))
    np.testing.assert_array_equal(run.steps, [0, 5])
    assert run.attrs["case"] == "b" and run.complete and run.attrs["summary"] == {"ok": 1}
    assert np.all(run.snapshot(1)["displacement"] == 5)
    bad = dict(mesh, points=np.ones((6, 2)))
    with pytest.raises(RunFileError, match="mesh"):
        RunWriter(path, bad, append=True)
    with pytest.raises(RunFileError, match="keep 9"):
        RunWriter(path, mesh, append=True, keep_history=9)
    assert read_run(path).complete  # a refused append leaves the file as it was
    with pytest.raises(RunFileError, match="no run file"):
        RunWriter(tmp_path / "none.h5", mesh, append=True)


# ------------------------------------------------------------------ lab-test runs (CPU)
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the small UCS (CPU, float32, checkpoint every 5 rows)."""
    out = tmp_path_factory.mktemp("reference")
    result = lab.run_lab(ucs_data(), out_dir=str(out))
    assert result.status == "complete"
    return out, result.to_json()


def _strip(summary):
    """The summary less what depends on the host and the run loop (timings, chunk counters)."""
    loop = ("wall_seconds", "phase_seconds", "loop_counters")
    return json.dumps({k: v for k, v in summary.items() if k not in loop})


def _toml(data):
    lines = []
    for sec, vals in data.items():
        lines.append(f"[{sec}]")
        for k, v in vals.items():
            lines.append(f"{k} = {json.dumps(v)}" if not isinstance(v, bool) else f"{k} = {str(v).lower()}")
    return "\n".join(lines) + "\n"


def test_killed_run_resumes_to_the_uninterrupted_result(reference, tmp_path):
    ref_dir, ref = reference
    cfg_path = tmp_path / "ucs.toml"
    cfg_path.write_text(_toml(ucs_data()))
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "warpfdem.cli", "run", str(cfg_path), "--out", str(run_dir)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    try:
        t_end = time.time() + 120
        while not (run_dir / files.CHECKPOINT_FILE).exists():
            assert p.poll() is None, f"the run ended before its first checkpoint: {p.stderr.read()}"
            assert time.time() < t_end, "no checkpoint after 120 s"
            time.sleep(0.02)
        time.sleep(0.3)  # a few rows past the checkpoint: the resume must cut them back
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert p.returncode == -signal.SIGKILL
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "incomplete"
    killed = read_run(run_dir / "run.h5")  # readable, every flushed row
    ck = checkpoint.read_extra(run_dir / files.CHECKPOINT_FILE)
    assert len(killed.history["step"]) >= ck["n_history"] == len(ck["track"]["rows"]) > 0
    assert killed.n_snapshots >= ck["n_snapshots"]
    assert not killed.complete

    # an edited config.json (a result-affecting key) is refused, naming the key: the checkpoint holds the
    # config the run was started with (issue 17: it once resumed to a hybrid result labelled complete)
    saved = (run_dir / files.CONFIG_FILE).read_text()
    edited = json.loads(saved)
    edited["material"]["tensile_strength"] *= 2
    (run_dir / files.CONFIG_FILE).write_text(json.dumps(edited))
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", "--resume", str(run_dir)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "material.tensile_strength" in r.stderr and "Traceback" not in r.stderr, r.stderr
    (run_dir / files.CONFIG_FILE).write_text(saved)

    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", "--resume", str(run_dir)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["status"] == "complete" and out["resumed_at_steps"] == [ck["step"]]
    assert out["peak_stress"] == ref["peak_stress"]  # bit-identical on the CPU
    got = json.loads((run_dir / "summary.json").read_text())
    want = json.loads((ref_dir / "summary.json").read_text())
    for k in ("peak_stress", "peak_strain", "youngs_modulus", "poisson_ratio", "broken_joints", "crack_length",
              "steps", "simulated_time", "energy_balance_error"):
        assert got[k] == want[k], k
    assert (run_dir / "history.csv").read_text() == (ref_dir / "history.csv").read_text()
    a, b = read_run(ref_dir / "run.h5"), read_run(run_dir / "run.h5")
    assert b.complete and a.history.keys() == b.history.keys()
    for k in a.history:
        assert np.array_equal(a.history[k], b.history[k]), k
    np.testing.assert_array_equal(a.steps, b.steps)
    for i in range(a.n_snapshots):
        for k in ("displacement", "stress", "damage", "joint_state"):
            assert np.array_equal(a.snapshot(i)[k], b.snapshot(i)[k]), (i, k)
    # the finished run's checkpoint is gone, and resuming it again says so instead of re-running
    assert not (run_dir / files.CHECKPOINT_FILE).exists()
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", "--resume", str(run_dir)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "already complete" in r.stderr, r.stderr
    assert json.loads((run_dir / "summary.json").read_text()) == got


def test_resume_refuses_a_changed_setting_naming_it(tmp_path):
    """--set on resume: a result-affecting key is refused by name; a neutral one (solver.max_steps, which
    only bounds the run) is accepted."""
    out = tmp_path / "run"
    data = ucs_data()
    data["solver"]["max_steps"] = 4000
    r = lab.run_lab(data, out_dir=str(out))
    assert r.status.startswith("incomplete: step limit")
    assert (out / files.CHECKPOINT_FILE).exists()  # stopped early: kept, to continue with more steps
    from warpfdem import cli

    assert cli.main(["run", "--resume", str(out), "--set", "test.platen_velocity=0.2"]) == 2
    more = lab.run_lab(lab.validate_config(dict(data, solver=dict(data["solver"], max_steps=5_000_000))),
                       out_dir=str(out), resume=True)
    assert more.complete and more.resumed_at_steps


def test_resume_needs_a_checkpoint(tmp_path):
    cfg = lab.validate_config(ucs_data())
    with pytest.raises(ConfigError, match="no checkpoint.npz"):
        lab.run_lab(cfg, out_dir=str(tmp_path), resume=True)
    from warpfdem import cli

    assert cli.main(["run", "--resume", str(tmp_path / "nothing")]) == 2


def test_two_runs_are_identical_and_checkpoints_do_not_perturb(reference, tmp_path):
    ref_dir, ref = reference
    again = lab.run_lab(ucs_data(), out_dir=str(tmp_path / "again")).to_json()
    assert _strip(again) == _strip(ref)
    assert (tmp_path / "again" / "history.csv").read_text() == (ref_dir / "history.csv").read_text()
    off = lab.run_lab(ucs_data(checkpoint_every=0), out_dir=str(tmp_path / "off")).to_json()
    assert not (tmp_path / "off" / files.CHECKPOINT_FILE).exists()
    # the reference checkpointed every 5 rows (removed when its test ended): many times over
    assert ref["history_rows"] > 10 * ucs_data()["output"]["checkpoint_every"]
    h_ref, h_off = read_history_csv(ref_dir / "history.csv"), read_history_csv(tmp_path / "off" / "history.csv")
    for k in h_ref:
        assert np.array_equal(h_ref[k], h_off[k]), k
    assert off["peak_stress"] == ref["peak_stress"]


def test_profiled_run_times_its_phases_and_changes_nothing(reference, tmp_path):
    """solver.profile = true only waits for the device: same history bit for bit; the summary's
    phase_seconds cover the run loop, the contact's parts ("contact/...") lie inside its phase,
    and its counters count the chunks and detections."""
    ref_dir, ref = reference
    data = ucs_data()
    data["solver"]["profile"] = True
    prof = lab.run_lab(data, out_dir=str(tmp_path / "prof")).to_json()
    assert (tmp_path / "prof" / "history.csv").read_text() == (ref_dir / "history.csv").read_text()
    ph, n = prof["phase_seconds"], prof["loop_counters"]
    assert ph["profiled"] and not ref["phase_seconds"]["profiled"]
    assert ph["steps"] > 0 and ph["contact"] > 0 and ph["callback"] > 0
    assert sum(v for k, v in ph.items() if k != "profiled" and "/" not in k) <= prof["wall_seconds"]
    parts = {k: v for k, v in ph.items() if k.startswith("contact/")}
    assert set(parts) == {"contact/flags", "contact/active", "contact/detect"}, parts
    assert all(v > 0 for v in parts.values()) and sum(parts.values()) <= ph["contact"]
    parts = {k: v for k, v in ph.items() if k.startswith("callback/")}
    assert set(parts) == {"callback/read", "callback/energies", "callback/measure", "callback/files"}, parts
    assert all(v > 0 for v in parts.values()) and sum(parts.values()) <= ph["callback"]
    assert n["chunks"] * 50 >= prof["steps"] and n["detections"] >= 1


def test_damaged_checkpoint_and_leftovers_are_named_not_tracebacks(tmp_path, capsys):
    """A truncated checkpoint.npz or a config.json that is not JSON: one line naming the file, exit 2.
    A killed checkpoint write's temporary file is removed by the next write; a finished run leaves none."""
    from warpfdem import cli

    out = tmp_path / "run"
    data = ucs_data()
    data["solver"]["max_steps"] = 4000
    lab.run_lab(data, out_dir=str(out))
    ck = out / files.CHECKPOINT_FILE
    good = ck.read_bytes()
    ck.write_bytes(good[: len(good) // 2])
    assert cli.main(["run", "--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "checkpoint" in err and "damaged" in err, err
    ck.write_bytes(good)
    (out / files.CONFIG_FILE).write_text("{not json")
    assert cli.main(["run", "--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "config.json is not valid JSON" in err, err
    stale = out / f".{files.CHECKPOINT_FILE}.999999.tmp"
    stale.write_bytes(b"half a checkpoint")
    lab.run_lab(ucs_data(), out_dir=str(tmp_path / "again"))
    stale2 = tmp_path / "again" / f".{files.CHECKPOINT_FILE}.999999.tmp"
    assert not stale2.exists()
    _, sol, st = _scene(lab.validate_config(ucs_data()), contact=False)
    checkpoint.save(ck, sol, st)
    assert not stale.exists()
    assert [p.name for p in (tmp_path / "again").iterdir() if p.name.startswith(".")] == []


def test_a_finished_run_is_not_overwritten_without_asking(reference, tmp_path, capsys):
    """`warpfdem run` into a directory that holds a run is refused (exit 2, naming --overwrite);
    with --overwrite the old run's files go first (no stale picture beside the new data)."""
    import shutil

    from warpfdem import cli

    ref_dir, _ = reference
    out = tmp_path / "run"
    shutil.copytree(ref_dir, out)
    (out / "stress_strain.png").write_bytes(b"an old picture")
    cfg_path = tmp_path / "ucs.toml"
    cfg_path.write_text(_toml(ucs_data()))
    before = (out / "summary.json").read_text()
    assert cli.main(["run", str(cfg_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "already holds a finished run (complete)" in err and "--overwrite" in err
    assert (out / "summary.json").read_text() == before
    assert cli.main(["run", str(cfg_path), "--out", str(out), "--overwrite"]) == 0
    assert not (out / "stress_strain.png").exists()  # pictures = false in this config: the old one is gone
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"


def test_ctrl_c_dropped_in_a_weakref_callback_still_stops_the_run(tmp_path, monkeypatch):
    """A SIGINT whose KeyboardInterrupt Python drops (raised inside a weakref callback) still stops
    the run, at its first history row: an incomplete run, not a finished one, and no "Exception
    ignored" traceback for it. Without the guard the run goes on to its end (what the subprocess
    test below once saw)."""
    import weakref

    from warpfdem.lab import interrupt

    class Body:
        pass

    reported = []  # what Python reports of exceptions it drops (the guard's hook passes the rest on)
    monkeypatch.setattr(sys, "unraisablehook", reported.append)
    # a test run started in the background (nohup, `cmd &` without job control) ignores SIGINT, and there
    # the guard is a no-op by design: this test gets the interactive handler it is about
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with interrupt.guard():
            body = Body()
            ref = weakref.ref(body, lambda _: interrupt._on_sigint(signal.SIGINT, None))  # noqa: F841
            del body  # the callback runs now and its KeyboardInterrupt is dropped
            with pytest.raises(KeyboardInterrupt):
                lab.run_lab(ucs_data(), out_dir=str(tmp_path))
    finally:
        signal.signal(signal.SIGINT, previous)
    run = read_run(tmp_path / "run.h5")
    assert not run.complete and len(run.history.get("step", [])) == 0  # stopped at its first row, unwritten
    assert reported == []
    interrupt.raise_pending()  # nothing left pending after the guard


def test_ctrl_c_ends_with_one_line_and_a_resumable_run(tmp_path):
    """SIGINT (Ctrl-C) after the first checkpoint: exit 130, one line naming --resume, no traceback; the
    run's summary says incomplete and `--resume` finishes it."""
    cfg_path = tmp_path / "ucs.toml"
    # ten times the rows: the first checkpoint comes 1 % into the run, so the signal lands inside it
    # (with 40 rows the tiny run could finish between the checkpoint's appearance and the signal)
    cfg_path.write_text(_toml(ucs_data(history_points=400)))
    run_dir = tmp_path / "run"
    # SIGINT back to its default in the child: a suite started as a background job (`.ci/run &`, no job
    # control) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    p = subprocess.Popen([sys.executable, "-m", "warpfdem.cli", "run", str(cfg_path), "--out", str(run_dir)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t_end = time.time() + 120
    while not (run_dir / files.CHECKPOINT_FILE).exists():
        assert p.poll() is None and time.time() < t_end, "no checkpoint"
        time.sleep(0.02)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    lines = [l for l in err.splitlines() if l.startswith("warpfdem:")]
    assert len(lines) == 1 and "--resume" in lines[0], err
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "incomplete"
    assert not read_run(run_dir / "run.h5").complete
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", "--resume", str(run_dir)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and json.loads(r.stdout)["status"] == "complete", r.stderr


def test_breakage_waits_at_most_its_chunks_and_resumes_bit_identically(tmp_path):
    """contact breakage_chunks = N: a breakage joins the contact at most N - 1 chunks late (or at
    once when the buffer is used up), so breakage re-detects less; the wait's counter is in the
    checkpoint, so a resume equals the uninterrupted run bit for bit; N = 1 is the default."""
    cfg = lab.validate_config(ucs_data(velocity=0.4))
    N = 4

    def logged(sol):
        log, inner = [], sol.contact._refresh

        def refresh(state, broke, redetect, travel):
            out = inner(state, broke, redetect, travel)
            log.append((broke, out[2], out[0]))  # broke, joined, re-detected
            return out

        sol.contact._refresh = refresh
        return log

    runs = {}
    for n in (1, N):
        _, sol, st = _scene(cfg, contact=dict(breakage_chunks=n))
        log = logged(sol)
        sol.run(st, 7000, interval=500)
        runs[n] = (sol, st, log)
    waits, longest = 0, 0
    for broke, joined, _ in runs[N][2]:
        waits = waits + 1 if broke and not joined else 0
        longest = max(longest, waits)
    assert longest >= 1, "no breakage waited: the test would not exercise breakage_chunks"
    assert longest <= N - 1, f"a breakage waited {longest} chunks (at most {N - 1})"
    assert all(joined for broke, joined, _ in runs[1][2] if broke), "with N = 1 every breakage joins at once"
    detections = {n: r[0].contact.bp.detections for n, r in runs.items()}
    assert detections[N] < detections[1], detections
    js1, jsN = runs[1][1].joint_state.numpy(), runs[N][1].joint_state.numpy()
    b1, bN = int((js1 > 0).sum()), int((jsN > 0).sum())
    assert bN >= 20 and abs(bN - b1) <= 0.1 * b1, (b1, bN)  # the same cracking, joined later (47 and 49 here)

    # resume in the middle of a wait: the counter comes back with the checkpoint
    _, sol, st = _scene(cfg, contact=dict(breakage_chunks=N))
    sol.run(st, 5500, interval=500)
    pending = sol.contact._chunks_since_detection
    assert pending > 0 and st.joint_broke.numpy()[0] == 1, "the checkpoint must fall in a wait"
    path = checkpoint.save(tmp_path / "ck.npz", sol, st)
    sol.run(st, 1500, interval=500)
    A = dynamic_arrays(sol, st)
    _, sol2, st2 = _scene(cfg, contact=dict(breakage_chunks=N))
    checkpoint.load(path, sol2, st2)
    assert sol2.contact._chunks_since_detection == pending
    sol2.run(st2, 1500, interval=500)
    assert_same(A, dynamic_arrays(sol2, st2), exact=True)
    with pytest.raises(ConfigError, match="breakage_chunks"):
        _scene(cfg, contact=dict(breakage_chunks=0))
