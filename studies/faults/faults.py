"""Fault cases of a hostile user, each through the real CLI, with the outcome tabulated.

Every case runs `warpfdem ...` in a subprocess on a small UCS (20 x 40 mm, h = 5 mm, CPU),
after a setup that breaks something (a bad value, an edited or damaged file, a kill, a
full disk, flipped bytes), and checks what a user must get: the expected exit code, a
one-line error (`warpfdem: error: ...` naming the problem) and no traceback, or a result
that is right and labelled truthfully. Writes results/<date>-<commit>.md and .json.

    python3 studies/faults/faults.py [--only NAME[,NAME]]

The disk-full case mounts a 6 MiB tmpfs (root on Linux); where mounting is not allowed it
is reported as skipped, not passed.
"""
import argparse
import datetime
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
BASE = """[test]
kind = "ucs"
width = 0.02
height = 0.04
platen_velocity = 0.1
[mesh]
element_size = 0.005
seed = 1
[material]
density = 2200.0
youngs_modulus = 26e9
poisson_ratio = 0.2
tensile_strength = 6e6
cohesion = 22e6
internal_friction_deg = 35.0
mode1_energy = 30.0
mode2_energy = 150.0
[solver]
device = "cpu"
[output]
pictures = false
progress = false
snapshots = 5
checkpoint_every = 5
"""


def cli(*args, timeout=600, **kw):
    return subprocess.run([sys.executable, "-m", "warpfdem.cli", *args], capture_output=True, text=True,
                          timeout=timeout, **kw)


def one_line(r) -> bool:
    lines = [l for l in r.stderr.splitlines() if l.startswith("warpfdem:")]
    return len(lines) >= 1 and "Traceback" not in r.stderr and all(
        l.startswith("warpfdem:") for l in r.stderr.strip().splitlines())


def write(d, text, name="c.toml"):
    p = os.path.join(d, name)
    with open(p, "w") as f:
        f.write(text)
    return p


def finished_run(d):
    cfg = write(d, BASE)
    r = cli("run", cfg, "--out", os.path.join(d, "run"))
    assert r.returncode == 0, r.stderr
    return cfg, os.path.join(d, "run")


def killed_run(d, sig=signal.SIGKILL):
    cfg = write(d, BASE)
    out = os.path.join(d, "run")
    p = subprocess.Popen([sys.executable, "-m", "warpfdem.cli", "run", cfg, "--out", out],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t_end = time.time() + 120
    while not os.path.exists(os.path.join(out, "checkpoint.npz")):
        if p.poll() is not None or time.time() > t_end:
            raise RuntimeError("no checkpoint")
        time.sleep(0.02)
    time.sleep(0.2)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    return cfg, out, p.returncode, err


# each case: (name, what it breaks, function(tmpdir) -> (passed: bool, detail: str))
def case_bad_value(d):
    r = cli("run", write(d, BASE.replace("poisson_ratio = 0.2", "poisson_ratio = 0.5")))
    return r.returncode == 2 and one_line(r) and "material.poisson_ratio" in r.stderr, r.stderr.strip()


def case_bool_number(d):
    r = cli("run", write(d, BASE.replace("density = 2200.0", "density = true")))
    return r.returncode == 2 and one_line(r) and "material.density" in r.stderr, r.stderr.strip()


def case_many_errors(d):
    text = BASE.replace("poisson_ratio = 0.2", "poisson_ratio = 0.7").replace('device = "cpu"', 'devise = "cpu"')
    r = cli("run", write(d, text))
    return (r.returncode == 2 and one_line(r) and r.stderr.count("warpfdem: error:") == 2
            and "did you mean 'device'" in r.stderr), r.stderr.strip()


def case_non_utf8(d):
    p = os.path.join(d, "c.toml")
    with open(p, "wb") as f:
        f.write(BASE.encode() + "# d\xe9formation\n".encode("latin-1"))
    r = cli("run", p)
    return r.returncode == 2 and one_line(r) and "UTF-8" in r.stderr, r.stderr.strip()


def case_size_before_meshing(d):
    t0 = time.time()
    r = cli("run", write(d, BASE.replace("element_size = 0.005", "element_size = 1e-5")))
    dt = time.time() - t0
    return r.returncode == 2 and one_line(r) and dt < 30, f"{dt:.1f} s: {r.stderr.strip()}"


def case_resume_edited_config(d):
    _, out, rc, _ = killed_run(d)
    path = os.path.join(out, "config.json")
    data = json.load(open(path))
    data["material"]["tensile_strength"] *= 2
    json.dump(data, open(path, "w"))
    r = cli("run", "--resume", out)
    return r.returncode == 2 and one_line(r) and "material.tensile_strength" in r.stderr, r.stderr.strip()


def case_kill_then_plain_h5py(d, trials=5):
    """SIGKILL at random moments (the default checkpoint_every = 50): between appends run.h5 is a closed
    file that plain h5py opens; a kill inside an append (a few ms per batch) leaves HDF5's write mark,
    which any warpfdem command clears (read_run -> recover), after which plain h5py opens it too."""
    import random

    import h5py

    from warpfdem.io import read_run

    rng = random.Random(7)
    plain = recovered = resumed = 0
    for k in range(trials):
        sub = os.path.join(d, f"t{k}")
        os.makedirs(sub)
        cfg = write(sub, BASE.replace("checkpoint_every = 5", "checkpoint_every = 50"))
        out = os.path.join(sub, "run")
        p = subprocess.Popen([sys.executable, "-m", "warpfdem.cli", "run", cfg, "--out", out],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_end = time.time() + 300
        while not os.path.exists(os.path.join(out, "checkpoint.npz")) and time.time() < t_end and p.poll() is None:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 1.5))
        p.kill()
        p.wait()
        try:
            with h5py.File(os.path.join(out, "run.h5"), "r") as f:
                len(f["history"]["step"])
            plain += 1
        except OSError:
            read_run(os.path.join(out, "run.h5"))  # clears the mark of a dead writer
            with h5py.File(os.path.join(out, "run.h5"), "r") as f:
                len(f["history"]["step"])
            recovered += 1
        r = cli("run", "--resume", out)
        resumed += r.returncode == 0 and json.loads(r.stdout)["status"] == "complete"
    return (plain + recovered == trials and resumed == trials,
            f"{trials} kills: {plain} opened in plain h5py as left, {recovered} killed inside an append and "
            f"opened after warpfdem's read_run cleared HDF5's write mark; {resumed} resumed to complete")


def case_sigint(d):
    _, out, rc, err = killed_run(d, signal.SIGINT)
    lines = [l for l in err.splitlines() if l.startswith("warpfdem:")]
    return rc == 130 and "Traceback" not in err and len(lines) == 1, err.strip().splitlines()[-1] if err else ""


def case_truncated_checkpoint(d):
    _, out, _, _ = killed_run(d)
    p = os.path.join(out, "checkpoint.npz")
    data = open(p, "rb").read()
    open(p, "wb").write(data[: len(data) // 3])
    r = cli("run", "--resume", out)
    return r.returncode == 2 and one_line(r) and "damaged" in r.stderr, r.stderr.strip()


def case_corrupt_config_json(d):
    _, out, _, _ = killed_run(d)
    open(os.path.join(out, "config.json"), "w").write("{half")
    r = cli("run", "--resume", out)
    return r.returncode == 2 and one_line(r) and "config.json" in r.stderr, r.stderr.strip()


def case_resume_finished(d):
    _, out = finished_run(d)
    before = open(os.path.join(out, "summary.json")).read()
    r = cli("run", "--resume", out)
    same = open(os.path.join(out, "summary.json")).read() == before
    return r.returncode == 0 and "already complete" in r.stderr and same, r.stderr.strip()


def case_overwrite(d):
    cfg, out = finished_run(d)
    r = cli("run", cfg, "--out", out)
    r2 = cli("run", cfg, "--out", out, "--overwrite")
    return (r.returncode == 2 and one_line(r) and "--overwrite" in r.stderr and r2.returncode == 0,
            r.stderr.strip())


def case_step_limit(d):
    r = cli("run", write(d, BASE), "--out", os.path.join(d, "run"), "--set", "solver.max_steps=2000")
    status = json.loads(r.stdout)["status"] if r.stdout.strip() else ""
    return r.returncode == 1 and status.startswith("incomplete: step limit"), status


def case_unbreakable(d):
    text = BASE.replace("tensile_strength = 6e6", "tensile_strength = 1e12").replace("cohesion = 22e6",
                                                                                     "cohesion = 1e12")
    t0 = time.time()
    r = cli("run", write(d, text), "--out", os.path.join(d, "run"), "--set", "test.max_axial_strain=0.001")
    status = json.loads(r.stdout)["status"] if r.stdout.strip() else r.stderr
    return r.returncode == 1 and status.startswith("strain limit"), f"{time.time() - t0:.0f} s: {status}"


def case_mesh_in_mm(d):
    import meshio
    import numpy as np

    from warpfdem import mesh as meshmod

    m = meshmod.rectangle(20.0, 40.0, 5.0, seed=1)  # millimetres
    path = os.path.join(d, "mm.msh")
    meshio.write(path, meshio.Mesh(np.c_[m.points, np.zeros(len(m.points))], [("triangle", m.triangles)]),
                 file_format="gmsh22", binary=False)
    r = cli("run", write(d, BASE.replace("seed = 1", f"seed = 1\nfile = '{path}'")), "--out", os.path.join(d, "r"),
            "--set", "solver.max_steps=200")
    s = json.loads(r.stdout) if r.stdout.strip() else {}
    warned = any("spans 40 m" in w or "mm?" in w for w in s.get("warnings", []))
    return warned, "; ".join(s.get("warnings", []))[:160]


def case_render_errors(d):
    _, out = finished_run(d)
    h5 = os.path.join(out, "run.h5")
    outs = [cli("render", h5, *a) for a in (["--field", "stres_yy"], ["--frame", "99"], ["--animation", "x.mp4"],
                                              ["--out", "x.jpg"])]
    ok = all(r.returncode == 2 and one_line(r) for r in outs) and "did you mean" in outs[0].stderr
    return ok, " | ".join(r.stderr.strip()[:60] for r in outs)


def case_flipped_bytes(d):
    _, out = finished_run(d)
    h5 = os.path.join(out, "run.h5")
    import h5py

    with h5py.File(h5, "r") as f:
        ds = f["snapshots"]["displacement"]
        offset = ds.id.get_chunk_info(0).byte_offset if ds.chunks else ds.id.get_offset()
    with open(h5, "r+b") as f:
        f.seek(offset + 100)
        f.write(os.urandom(400))
    r = cli("render", h5, "--backend", "matplotlib", "--frame", "0")  # the frame whose chunk was hit
    return r.returncode == 2 and one_line(r) and "checksum" in r.stderr, r.stderr.strip()[:160]


def case_disk_full(d):
    mnt = os.path.join(d, "small")
    os.makedirs(mnt)
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", mnt], capture_output=True, text=True)
    if m.returncode != 0:
        return None, f"skipped: cannot mount a tmpfs here ({m.stderr.strip()[:80]})"
    try:
        cfg = write(d, BASE.replace("snapshots = 5", "snapshots = 400"))
        r = cli("run", cfg, "--out", os.path.join(mnt, "run"), "--set", "mesh.element_size=0.002")
        rows = None
        try:
            import h5py

            with h5py.File(os.path.join(mnt, "run", "run.h5"), "r") as f:
                rows = len(f["history"]["step"])
        except Exception as exc:  # noqa: BLE001 - reported
            rows = f"unreadable ({exc})"
        return (r.returncode == 2 and one_line(r) and "Traceback" not in r.stderr,
                f"rc {r.returncode}; {r.stderr.strip()[:120]}; rows kept: {rows}")
    finally:
        subprocess.run(["umount", mnt], capture_output=True)


CASES = [
    ("bad_value", "material.poisson_ratio = 0.5", case_bad_value),
    ("bool_number", "material.density = true", case_bool_number),
    ("many_errors", "two mistakes, one misspelt key", case_many_errors),
    ("non_utf8", "a Latin-1 config file", case_non_utf8),
    ("size_before_meshing", "mesh.element_size = 1e-5 (5e6+ triangles)", case_size_before_meshing),
    ("resume_edited_config", "kill, edit material.tensile_strength in config.json, resume", case_resume_edited_config),
    ("kill_then_plain_h5py", "5 SIGKILLs at random moments; plain h5py.File(run.h5); resume", case_kill_then_plain_h5py),
    ("sigint", "Ctrl-C after a checkpoint", case_sigint),
    ("truncated_checkpoint", "checkpoint.npz cut to a third, resume", case_truncated_checkpoint),
    ("corrupt_config_json", "config.json not JSON, resume", case_corrupt_config_json),
    ("resume_finished", "--resume of a finished run", case_resume_finished),
    ("overwrite", "run into a finished run's directory (then --overwrite)", case_overwrite),
    ("step_limit", "solver.max_steps = 2000", case_step_limit),
    ("unbreakable", "strengths 1e12 Pa, max_axial_strain 0.001", case_unbreakable),
    ("mesh_in_mm", "mesh.file with coordinates in mm", case_mesh_in_mm),
    ("render_errors", "render: misspelt field, frame 99, .mp4, .jpg", case_render_errors),
    ("flipped_bytes", "400 random bytes inside run.h5's displacement data, render", case_flipped_bytes),
    ("disk_full", "a 6 MiB tmpfs as the run directory", case_disk_full),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default="")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args()
    only = set(filter(None, args.only.split(",")))
    rows = []
    for name, what, fn in CASES:
        if only and name not in only:
            continue
        d = tempfile.mkdtemp(prefix=f"fault_{name}_")
        t0 = time.time()
        try:
            ok, detail = fn(d)
        except Exception as exc:  # noqa: BLE001 - a case that crashes the harness is a failure
            ok, detail = False, f"harness: {type(exc).__name__}: {exc}"
        finally:
            shutil.rmtree(d, ignore_errors=True)
        outcome = "skipped" if ok is None else ("pass" if ok else "FAIL")
        rows.append(dict(case=name, fault=what, outcome=outcome, detail=detail, seconds=round(time.time() - t0, 1)))
        print(f"{outcome:7s} {name}: {detail[:150]}", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip() or "unknown"
    date = datetime.date.today().isoformat()
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"cpu-{date}-{commit}")
    with open(stem + ".json", "w") as f:
        json.dump(dict(date=date, commit=commit, cases=rows), f, indent=2)
    lines = [f"# Fault cases through the CLI (CPU, {date}, {commit})", "",
             "| case | fault | outcome | what the user got | s |", "|---|---|---|---|---:|"]
    for r in rows:
        detail = r["detail"].replace("|", "/").replace("\n", " ")[:200]
        lines.append(f"| {r['case']} | {r['fault']} | {r['outcome']} | {detail} | {r['seconds']:.0f} |")
    n_fail = sum(r["outcome"] == "FAIL" for r in rows)
    lines += ["", f"{sum(r['outcome'] == 'pass' for r in rows)} pass, {n_fail} fail, "
              f"{sum(r['outcome'] == 'skipped' for r in rows)} skipped."]
    with open(stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
