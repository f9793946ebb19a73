"""Sweeps on Dask (warpfdem.sweep, `warpfdem sweep`): the sweep file, the table, statistics, failures.

The runs are tiny UCS specimens (20 x 40 mm at h = 5-6 mm, about 110 triangles, fast platens,
20 history points: 2-3 s each on the CPU). A sweep's rows must hold the same numbers, to the
bit, as `warpfdem run` of the same config (the CPU backend is deterministic, and each task is
an independent run in its own worker process).
"""
import json
import math
import os
import re
import signal
import threading
import time

import numpy as np
import pandas as pd
import pytest

from warpfdem import sweep as sw
from warpfdem.cli import main
from warpfdem.errors import ConfigError
from warpfdem.sweep import tasks as tasksmod

ROOT = os.path.join(os.path.dirname(__file__), "..")

TINY = """
[test]
kind = "ucs"
width = 0.02
height = 0.04
platen_velocity = 1.0
platen_friction_deg = 5.0
stop_after_peak = 0.7

[mesh]
element_size = 0.005
seed = 1

[material]
density = 2200.0
youngs_modulus = 26e9
poisson_ratio = 0.2
tensile_strength = 6.0e6
cohesion = 22e6
internal_friction_deg = 35.0
fracture_friction_deg = 30.0
mode1_energy = 30.0
mode2_energy = 150.0
damping = 0.1

[solver]
device = "cpu"

[output]
snapshots = 0
history_points = 20
"""

#: LabResult columns that measure the machine, not the test (and an attempt's restart)
TIMING = re.compile(r"^(wall_seconds|phase_seconds\..*|loop_counters\..*|resumed_at_steps)$")


def _toml(tables: dict) -> str:
    lines = []
    for section, table in tables.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, (bool, np.bool_)) or isinstance(b, (bool, np.bool_)):
        return bool(a) == bool(b)
    if isinstance(a, (int, float, np.number)) and isinstance(b, (int, float, np.number)):
        return float(a) == float(b)  # to the bit: no tolerance
    return a == b


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep_base")
    p = d / "tiny_ucs.toml"
    p.write_text(TINY)
    return p


def _sweep_file(path, base, body):
    path.write_text(f'[sweep]\nbase = "{base}"\n{body}')
    return path


# ------------------------------------------------------------------ the sweep file, no runs
def test_sweep_file_expands_grid_samples_and_seeds(base):
    s = sw.load(data={"sweep": {"base": str(base), "seeds": 3, "seed_start": 4},
                      "grid": {"mesh.element_size": [0.005, 0.006], "material": {"tensile_strength": [5e6, 6e6]}},
                      "sample": {"method": "lhs", "n": 5, "seed": 1,
                                 "ranges": {"material.cohesion": [15e6, 30e6],
                                            "output.history_points": {"lo": 10, "hi": 100, "log": True}}}})
    assert s.factors == ["mesh.element_size", "material.tensile_strength", "material.cohesion",
                         "output.history_points", "mesh.seed"]
    assert len(s.runs) == 2 * 2 * 5 * 3 and s.seed_repeats
    assert len({r.run_id for r in s.runs}) == len(s.runs)
    assert {r.factors["mesh.seed"] for r in s.runs} == {4, 5, 6}
    # the Latin hypercube: one point in each fifth of each range; an integer key stays an integer
    c = sorted({r.factors["material.cohesion"] for r in s.runs})
    assert len(c) == 5 and sorted(int((x - 15e6) / 3e6) for x in c) == [0, 1, 2, 3, 4]
    hp = {r.factors["output.history_points"] for r in s.runs}
    assert all(isinstance(v, int) and 10 <= v <= 100 for v in hp)
    # the factors land in each run's validated config; the task defaults too (no pictures, no live progress)
    r = s.runs[-1]
    assert r.config["mesh"]["seed"] == 6 and r.config["material"]["cohesion"] == r.factors["material.cohesion"]
    assert r.config["output"]["pictures"] is False and r.config["output"]["progress"] is False
    # the identity is the result-affecting config: a result-neutral key does not change it
    from warpfdem.lab import validate_config

    cfg = validate_config(r.config)
    assert sw.run_id(cfg) == r.run_id == sw.run_id(cfg.replace(**{"solver.device": "auto", "output.dir": "x"}))
    assert sw.run_id(cfg.replace(**{"mesh.seed": 99})) != r.run_id


def test_sweep_file_errors_name_every_key_at_once(base, tmp_path, capsys):
    bad = {"sweep": {"base": str(base), "seed": 3, "batch": 0},
           "grid": {"mesh.elment_size": [1.0], "solver.precision": "float64"},
           "sample": {"n": 4, "ranges": {"material.cohesion": [3e7, 1e7], "output.pictures": [0, 1]}},
           "cluster": {"scheduler": "slrum"}}
    with pytest.raises(ConfigError) as exc:
        sw.load(data=bad)
    lines = str(exc.value).splitlines()
    for want in ("unknown key sweep.seed: did you mean 'seeds'?", "sweep.batch = 0",
                 "did you mean 'mesh.element_size'?", "grid.solver.precision = 'float64': a non-empty list",
                 "sample.ranges.material.cohesion = [30000000.0, 10000000.0]: must be [lo, hi] with lo < hi",
                 "sample.ranges.output.pictures: output.pictures is not a number",
                 "cluster.scheduler = 'slrum': did you mean 'slurm'?"):
        assert any(want in line for line in lines), (want, lines)
    # a level that no lab test accepts names the run; a factor that cannot change the result is refused
    with pytest.raises(ConfigError, match=r"run 0 \(mesh.element_size=-1\): mesh.element_size = -1"):
        sw.load(data={"sweep": {"base": str(base)}, "grid": {"mesh.element_size": [-1, 0.005]}})
    with pytest.raises(ConfigError, match="same result-affecting config as run 0"):
        sw.load(data={"sweep": {"base": str(base)}, "grid": {"solver.device": ["cpu", "auto"]}})
    # the batch system's block: validated here, where no batch system exists
    with pytest.raises(ConfigError) as exc:
        sw.load(data={"sweep": {"base": str(base)}, "cluster": {"scheduler": "slurm"},
                      "jobqueue": {"walltime": "2h", "memory": "lots", "jobs": 0}})
    msg = str(exc.value)
    assert "jobqueue.walltime = '2h'" in msg and "jobqueue.memory = 'lots'" in msg and "jobqueue.jobs = 0" in msg
    assert "jobqueue.cores is required for cluster.scheduler = 'slurm'" in msg
    # the CLI: one line per problem, exit 2, nothing run
    f = _sweep_file(tmp_path / "bad.toml", base, '[grid]\n"mesh.elment_size" = [0.005]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("warpfdem: error: grid.mesh.elment_size") and not (tmp_path / "out").exists()


def test_slurm_block_dry_run_prints_the_job_script(base, tmp_path, capsys):
    f = _sweep_file(tmp_path / "slurm.toml", base, """seeds = 8
[grid]
"mesh.element_size" = [0.005, 0.006]
[cluster]
scheduler = "slurm"
[jobqueue]
queue = "gpu"
account = "rockmech"
cores = 8
memory = "32GB"
walltime = "04:00:00"
jobs = 4
gpus_per_job = 1
prologue = ["module load cuda/12.4"]
""")
    assert main(["sweep", str(f), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out, err = capsys.readouterr()
    for line in ("#SBATCH -p gpu", "#SBATCH -A rockmech", "#SBATCH --cpus-per-task=8", "#SBATCH -t 04:00:00",
                 "#SBATCH --gres=gpu:1", "module load cuda/12.4", "--nthreads 1"):
        assert line in out, line
    # one worker per GPU job; the 16 small specimens batched 4 to a task over the 4 GPUs
    assert "16 runs as 4 tasks on jobqueue workers with GPUs" in err
    assert not (tmp_path / "out").exists()
    # --scheduler overrides the file: a local dry run prints no script
    assert main(["sweep", str(f), "--out", str(tmp_path / "out"), "--dry-run", "--scheduler", "local"]) == 0
    assert "#SBATCH" not in capsys.readouterr().out


def test_task_batching_plan(base):
    s = sw.load(data={"sweep": {"base": str(base), "seeds": 10}, "grid": {"mesh.element_size": [0.005, 0.002]}})
    assert [len(t) for t in sw.plan_tasks(s.runs, "auto", gpu=False, max_triangles=20_000)] == [1] * 20
    gpu = sw.plan_tasks(s.runs, "auto", gpu=True, max_triangles=20_000, workers=2)
    assert sorted(len(t) for t in gpu) == [4, 8, 8] and sum(len(t) for t in gpu) == 20
    big = sw.plan_tasks(s.runs, "auto", gpu=True, max_triangles=200)  # h = 2 mm is not small: alone
    assert sorted(len(t) for t in big) == [1] * 10 + [2, 8]
    assert [len(t) for t in sw.plan_tasks(s.runs, 3, gpu=False, max_triangles=1)] == [3] * 6 + [2]


def test_seed_statistics_and_figures(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    for h in (0.004, 0.003, 0.002):
        for seed in range(1, 9):
            rows.append({"run_id": f"{h}-{seed}", "mesh.element_size": h, "mesh.seed": seed, "task_status": "ok",
                         "test": "ucs", "status": "complete" if seed != 8 else "strain limit: ...",
                         "ucs": 60e6 + 1e9 * h + rng.normal(0, 2e6), "bts": float("nan"),
                         "youngs_modulus": 25e9 + rng.normal(0, 1e8), "poisson_ratio": 0.2 + rng.normal(0, 0.01)})
    df = pd.DataFrame(rows)
    res = sw.write_statistics(str(tmp_path), df, ["mesh.element_size", "mesh.seed"])
    st = res["stats"]
    assert set(st["quantity"]) == {"ucs", "E", "nu"} and len(st) == 9
    one = st[(st["mesh.element_size"] == 0.003) & (st["quantity"] == "ucs")].iloc[0]
    x = df[(df["mesh.element_size"] == 0.003) & (df["status"] == "complete")]["ucs"].to_numpy() / 1e6
    from scipy import stats

    half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    assert one["n"] == 7 and one["n_runs"] == 8 and one["n_complete"] == 7
    assert one["mean"] == pytest.approx(x.mean()) and one["std"] == pytest.approx(x.std(ddof=1))
    assert (one["ci_low"], one["ci_high"]) == pytest.approx((x.mean() - half, x.mean() + half))
    t = sw.t_interval([1.0, 2.0, 3.0, 4.0])
    assert t["ci_high"] - t["mean"] == pytest.approx(3.182446305 * 1.290994449 / 2.0)
    names = {os.path.basename(p) for p in res["files"]}
    assert names == {"stats.csv", "stats.md", "strength_vs_element_size.png", "histograms.png"}
    assert "| ucs | 0.003 | ucs [MPa] | 7 of 8 |" in (tmp_path / "stats.md").read_text()


def test_flatten_row():
    from warpfdem.lab import LabResult

    r = LabResult(test="bd", status="complete", bts=5e6, broken_joints=dict(total=3, mode1=3),
                  patterns=dict(orientation_counts=[1, 2]), warnings=["w"], config=dict(mesh=dict(seed=1)))
    row = tasksmod.flatten(r.to_json())
    assert row["broken_joints.total"] == 3 and row["patterns.orientation_counts"] == "[1, 2]"
    assert row["warnings"] == '["w"]' and json.loads(row["config"]) == {"mesh": {"seed": 1}}
    assert math.isnan(row["ucs"]) and math.isnan(row["youngs_modulus"]) and "batch" not in row
    assert "crack_events_cumulative.total" not in row and "units" not in row


# ------------------------------------------------------------------ sweeps that run
@pytest.fixture(scope="module")
def swept(base, tmp_path_factory):
    """A 4-run sweep (2 element sizes x 2 seeds) on a LocalCluster of 2 worker processes that starts
    and stops with the command, and `warpfdem run` of each run's config on its own."""
    d = tmp_path_factory.mktemp("swept")
    f = _sweep_file(d / "seeds.toml", base, 'seeds = 2\n[grid]\n"mesh.element_size" = [0.005, 0.006]\n'
                                            '[cluster]\nworkers = 2\n')
    out = d / "out"
    t0 = time.perf_counter()
    rc = main(["sweep", str(f), "--out", str(out)])
    wall = time.perf_counter() - t0
    table = sw.read_table(str(out))
    singles = {}
    for _, row in table.iterrows():
        cfg = json.loads(row["config"])
        p = d / f"{row['run_id']}.toml"
        p.write_text(_toml(cfg))
        assert main(["run", str(p), "--out", str(d / "single" / row["run_id"])]) == 0
        with open(d / "single" / row["run_id"] / "summary.json") as fh:
            singles[row["run_id"]] = tasksmod.flatten(json.load(fh))
    return dict(file=f, out=out, rc=rc, table=table, singles=singles, wall=wall, dir=d)


def test_sweep_rows_match_single_runs_to_the_bit(swept):
    assert swept["rc"] == 0
    df = swept["table"]
    assert len(df) == 4 and (df["task_status"] == "ok").all() and (df["status"] == "complete").all()
    assert sorted(zip(df["mesh.element_size"], df["mesh.seed"])) == [(0.005, 1), (0.005, 2), (0.006, 1), (0.006, 2)]
    assert df["worker"].nunique() == 2  # both worker processes ran tasks
    assert (df["device"] == "cpu").all() and (df["attempts"] == 1).all() and (df["task_wall_seconds"] > 0).all()
    # the seeds are different mesh realisations
    assert df.groupby("mesh.element_size")["ucs"].nunique().min() == 2
    for _, row in df.iterrows():
        single = swept["singles"][row["run_id"]]
        diff = [(k, row[k], v) for k, v in single.items() if not TIMING.match(k) and not _same(row[k], v)]
        assert not diff, (row["run_id"], diff)
        assert (swept["out"] / row["run_dir"] / "summary.json").is_file()
        assert (swept["out"] / row["run_dir"] / tasksmod.ROW_FILE).is_file()
    # the CSV holds the same numbers as the Parquet
    csv = pd.read_csv(swept["out"] / "results.csv")
    assert csv["ucs"].tolist() == df["ucs"].tolist() and csv["run_id"].tolist() == df["run_id"].tolist()
    # seed statistics of the two element sizes
    st = pd.read_csv(swept["out"] / "stats.csv")
    ucs = st[st["quantity"] == "ucs"].set_index("mesh.element_size")
    for h, g in df.groupby("mesh.element_size"):
        assert ucs.loc[h, "n"] == 2 and ucs.loc[h, "mean"] == pytest.approx(g["ucs"].mean() / 1e6)
    assert (swept["out"] / "strength_vs_element_size.png").is_file()


def test_rerun_skips_finished_rows(swept, capsys):
    before = sw.read_table(str(swept["out"]))
    t0 = time.perf_counter()
    assert main(["sweep", str(swept["file"]), "--out", str(swept["out"])]) == 0
    out = capsys.readouterr().out
    assert "4 already done, 0 ran" in out
    after = sw.read_table(str(swept["out"]))
    assert after["finished_at"].tolist() == before["finished_at"].tolist()
    assert time.perf_counter() - t0 < swept["wall"]
    # a row the table lost (the driver killed after the task) comes back from its run directory's row.json
    from warpfdem.sweep.table import ResultsTable

    t = ResultsTable(str(swept["out"]))
    lost = t.rows.pop(after["run_id"].iloc[0])
    t.write()
    assert len(sw.read_table(str(swept["out"]))) == 3
    res = sw.run_sweep(str(swept["file"]), str(swept["out"]), log=lambda m: None)
    assert res["recovered"] == 1 and res["ran"] == 0 and res["ok"] == 4
    back = sw.read_table(str(swept["out"])).set_index("run_id").loc[lost["run_id"]]
    assert back["ucs"] == lost["ucs"] and back["finished_at"] == lost["finished_at"]


@pytest.fixture(scope="module")
def cluster():
    """A running cluster of 2 worker processes (with nannies, which restart a killed worker)."""
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None)
    yield c
    c.close()


def test_killed_worker_and_failed_run(swept, base, cluster, tmp_path):
    """A worker killed mid-task (after its run's first checkpoint): Dask runs the task again, which
    continues from the checkpoint to the same bits. A run that fails is a row with its error."""
    f = _sweep_file(tmp_path / "kill.toml", base, 'seeds = 2\n[grid]\n"solver.time_step" = [0.0, 1.0]\n'
                                                 '[base.output]\ncheckpoint_every = 20\n')
    s = sw.load(str(f), scheduler=cluster.scheduler_address)
    assert len(s.runs) == 4
    victim = next(r for r in s.runs if r.factors == {"solver.time_step": 0.0, "mesh.seed": 1})
    vdir = tmp_path / "out" / "runs" / victim.run_id
    killed = {}

    def kill_after_checkpoint():
        t_end = time.time() + 120
        while time.time() < t_end and "pid" not in killed:
            if (vdir / "checkpoint.npz").is_file() and (vdir / tasksmod.ATTEMPT_FILE).is_file():
                with open(vdir / tasksmod.ATTEMPT_FILE) as fh:
                    pid = json.load(fh)["pid"]
                assert pid != os.getpid()
                os.kill(pid, signal.SIGKILL)  # the worker process this test's cluster started
                killed["pid"] = pid
            time.sleep(0.01)

    th = threading.Thread(target=kill_after_checkpoint, daemon=True)
    th.start()
    res = sw.run_sweep(s, str(tmp_path / "out"), log=lambda m: None)
    th.join(5)
    assert "pid" in killed
    assert res["ran"] == 4 and res["ok"] == 2 and res["failed"] == 2
    df = sw.read_table(str(tmp_path / "out")).set_index("run_id")
    assert len(df) == 4
    bad = df[df["task_status"] == "error"]
    assert len(bad) == 2 and (bad["solver.time_step"] == 1.0).all() and (bad["status"] == "error").all()
    assert bad["error"].str.startswith("TimeStepError: solver.time_step = 1 s exceeds the stable limit").all()
    # the killed run: a second attempt, resumed from the checkpoint, to the bits of the single run
    v = df.loc[victim.run_id]
    assert v["task_status"] == "ok" and v["attempts"] == 2 and v["resumed_at_steps"] != "[]"
    ref = swept["table"].set_index("mesh.seed")
    ref = ref[ref["mesh.element_size"] == 0.005]
    for rid, row in df[df["task_status"] == "ok"].iterrows():
        single = swept["singles"][ref.loc[row["mesh.seed"], "run_id"]]
        diff = [(k, row[k], v) for k, v in single.items()
                if not TIMING.match(k) and k not in ("config",) and not _same(row[k], v)]
        assert not diff, (rid, diff)
    # a rerun keeps the finished rows and tries the failed runs again
    res = sw.run_sweep(s, str(tmp_path / "out"), log=lambda m: None)
    assert res["skipped"] == 2 and res["ran"] == 2 and res["failed"] == 2


def test_calibrator_runs_on_dask(cluster, tmp_path):
    """calibration.executor = "dask": the independent runs of a step go to the [cluster] (here a running
    one, by its address), with the same results as one after the other."""
    from warpfdem import calibrate

    data = dict(targets=dict(density=2200.0, youngs_modulus=22e9, poisson_ratio=0.2, ucs=90e6,
                             bd_tensile_strength=8e6),
                specimens=dict(ucs_width=0.02, ucs_height=0.04, bd_diameter=0.02),
                test=dict(platen_velocity=1.0), mesh=dict(element_size=0.005),
                solver=dict(device="cpu"),
                calibration=dict(executor="dask", history_points=20),
                cluster=dict(scheduler=cluster.scheduler_address))
    tg = calibrate.load_targets(data=data)
    cal = calibrate.Calibrator(tg, str(tmp_path / "dask"))
    jobs = [("ucs", cal.material(), 0.0), ("ucs", cal.material(cohesion=18e6), 0.0)]
    try:
        on_dask = cal.simulate("t", jobs)
    finally:
        cal.close()
    data["calibration"]["executor"] = "local"
    serial = calibrate.Calibrator(calibrate.load_targets(data=data), str(tmp_path / "serial")).simulate("t", jobs)
    # batched, in batches of one (calibration.batch_size = 1): one task each, the single runs' results
    data["calibration"].update(executor="dask", batch=True, batch_size=1)
    cal = calibrate.Calibrator(calibrate.load_targets(data=data), str(tmp_path / "dask_batches"))
    try:
        batches = cal.simulate("t", jobs)
    finally:
        cal.close()
    for a, b, c in zip(on_dask, serial, batches):
        assert a.complete and (a.peak_stress, a.steps, a.broken_joints) == (b.peak_stress, b.steps, b.broken_joints)
        assert (c.peak_stress, c.steps, c.broken_joints) == (b.peak_stress, b.steps, b.broken_joints)
    assert on_dask[0].peak_stress != on_dask[1].peak_stress
    with pytest.raises(ConfigError, match="jobqueue.cores is required"):
        calibrate.load_targets(data=dict(data, calibration=dict(executor="dask"), cluster=dict(scheduler="pbs")))


def test_readme_sweep_files_and_the_study_load():
    """The README's sweep file and [jobqueue] block, and the study's sweep files, are valid as written."""
    import tomllib

    text = open(os.path.join(ROOT, "README.md")).read()
    sec = text[text.index("## Sweeps"):text.index("## Python API")]
    blocks = re.findall(r"```toml\n(.*?)```", sec, flags=re.S)
    data = tomllib.loads(blocks[0])
    where = os.path.join(ROOT, "studies", "seed_scatter", "readme_example.toml")  # base resolves from here
    s = sw.load(where, data=data)
    assert len(s.runs) == 2 * 4 * 8 and s.factors == ["mesh.element_size", "material.cohesion", "mesh.seed"]
    jq = sw.load(where, data=dict(data, cluster={"scheduler": "slurm"}, **tomllib.loads(blocks[1])))
    assert jq.jobqueue["gpus_per_job"] == 1 and jq.jobqueue["memory"] == "32GB"
    assert "warpfdem sweep SWEEP.toml --out runs/sweep --scheduler slurm" in sec
    for test in ("ucs", "bd"):
        s = sw.load(os.path.join(ROOT, "studies", "seed_scatter", f"{test}.toml"))
        assert len(s.runs) == 48 and s.seed_repeats and s.runs[0].config["test"]["kind"] == test


def test_batched_task(base, cluster, tmp_path):
    """sweep.batch = 2: two runs side by side in one model (warpfdem.lab.run_batch), one row and one run
    directory each (what a GPU worker does with small specimens)."""
    f = _sweep_file(tmp_path / "batch.toml", base, 'seeds = 2\nbatch = 2\n')
    res = sw.run_sweep(str(f), str(tmp_path / "out"), scheduler=cluster.scheduler_address, log=lambda m: None)
    assert res["ran"] == 2 and res["ok"] == 2
    df = sw.read_table(str(tmp_path / "out"))
    assert (df["batch_size"] == 2).all() and (df["batch.size"] == 2).all() and sorted(df["batch.index"]) == [0, 1]
    assert (df["status"] == "complete").all() and df["ucs"].nunique() == 2 and df["worker"].nunique() == 1
    for d in df["run_dir"]:
        assert (tmp_path / "out" / d / "summary.json").is_file()
