"""Where sweep tasks run: a Dask cluster (dask.distributed), from a laptop to a batch system.

    [cluster]
    scheduler = "local"     # local: a LocalCluster that starts and stops with the command (one worker
                            #   per GPU with dask-cuda on a GPU host, else one per core);
                            # an address ("tcp://host:8786"): join a running cluster;
                            # "slurm" | "pbs" | "lsf": workers started as batch jobs by dask-jobqueue
    workers = 0             # local: the number of worker processes (0 = one per GPU, else per core)
    gpu = "auto"            # local: true = one worker per GPU (dask-cuda), false = CPU workers
    dashboard = ""          # local/jobqueue: the dashboard's address (e.g. ":8787"; needs bokeh); "" = none
    timeout = 120           # [s] to wait for the first worker (an address, a batch system)

    [jobqueue]              # the batch jobs (dask-jobqueue); a key left out comes from Dask's own
    queue = "gpu"           # jobqueue config (~/.config/dask/jobqueue.yaml, jobqueue.<system>.*)
    account = "rock-mech"
    cores = 8               # CPU cores per job
    memory = "32GB"         # memory per job
    walltime = "04:00:00"
    jobs = 4                # jobs to start (adapt = true: at most this many, scaled to the work)
    gpus_per_job = 1        # > 0: a GPU job (Slurm: --gres=gpu:N), one worker per GPU
    processes = 0           # worker processes per job; 0 = one per GPU (GPU jobs) or one per core
    job_extra = ["--constraint=a100"]          # more scheduler directives
    prologue = ["module load cuda/12.4"]       # shell lines before the worker starts

Everything is validated when the sweep file is read; a batch system is only contacted when
the sweep runs (`warpfdem sweep ... --dry-run` prints the job script instead).
"""
from __future__ import annotations

import contextlib
import os
import re

from .. import config as configmod
from ..errors import ConfigError

JOBQUEUE_SYSTEMS = ("slurm", "pbs", "lsf")
_ADDRESS = re.compile(r"^((tcp|tls|ucx|inproc|ws|wss)://)?[A-Za-z0-9_.\-\[\]:]+:\d+$")
_WALLTIME = re.compile(r"^(\d+-)?(\d+:)?\d{1,2}:\d{2}$")


def _gpu_option(key, v):
    if v not in (True, False, "auto"):
        raise ConfigError(f'{key} = {v!r}: must be true, false or "auto"')
    return v


def _scheduler_check(key, v):
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{key} = {v!r}: \"local\", a scheduler address (tcp://host:port) or one of "
                          f"{', '.join(JOBQUEUE_SYSTEMS)}")
    if v in ("local", *JOBQUEUE_SYSTEMS) or _ADDRESS.match(v):
        return v
    close = configmod.closest(v, ["local", *JOBQUEUE_SYSTEMS])
    hint = f"did you mean {close!r}? " if close else ""
    raise ConfigError(f"{key} = {v!r}: {hint}(\"local\", a scheduler address such as tcp://host:8786, or one of "
                      f"{', '.join(JOBQUEUE_SYSTEMS)})")


def _memory_check(key, v):
    from dask.utils import parse_bytes

    if not isinstance(v, str):
        raise ConfigError(f"{key} = {v!r}: a memory size in quotes, e.g. \"32GB\"")
    try:
        n = parse_bytes(v)
    except (ValueError, TypeError):
        raise ConfigError(f"{key} = {v!r}: not a memory size (e.g. \"32GB\", \"500MiB\")") from None
    if n <= 0:
        raise ConfigError(f"{key} = {v!r}: must be > 0")
    return v


def _walltime_check(key, v):
    if not isinstance(v, str) or not _WALLTIME.match(v):
        raise ConfigError(f"{key} = {v!r}: a wall time \"HH:MM:SS\" (or \"D-HH:MM:SS\", \"MM:SS\")")
    return v


def _lines_check(key, v):
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ConfigError(f"{key} = {v!r}: a list of strings")
    return list(v)


CLUSTER_SCHEMA = {
    "scheduler": ("local", _scheduler_check),
    "workers": (0, configmod.integer(0)),
    "gpu": ("auto", _gpu_option),
    "dashboard": ("", configmod.string),
    "timeout": (120.0, configmod.number(0, lo_open=True)),
}

#: None: not given here; dask-jobqueue then takes Dask's jobqueue.<system>.<key> (or its own default)
JOBQUEUE_SCHEMA = {
    "queue": (None, configmod.string),
    "account": (None, configmod.string),
    "cores": (None, configmod.integer(1)),
    "memory": (None, _memory_check),
    "walltime": (None, _walltime_check),
    "jobs": (1, configmod.integer(1)),
    "adapt": (False, configmod.bool_check),
    "gpus_per_job": (0, configmod.integer(0)),
    "processes": (0, configmod.integer(0)),
    "job_extra": ([], _lines_check),
    "prologue": ([], _lines_check),
    "job_name": ("warpfdem", configmod.string),
    "interface": (None, configmod.string),
    "local_directory": (None, configmod.string),
    "log_directory": (None, configmod.string),
    "python": (None, configmod.string),
}


def kind(cluster: dict) -> str:
    """"local", "address" or "jobqueue"."""
    s = cluster["scheduler"]
    return "local" if s == "local" else ("jobqueue" if s in JOBQUEUE_SYSTEMS else "address")


def check(cluster: dict, jobqueue: dict, raw_jobqueue: dict | None = None) -> list[str]:
    """The problems of [cluster] and [jobqueue] beyond their schema (one line each, naming the key).
    raw_jobqueue: the [jobqueue] table as written (a key given there but refused has its own error)."""
    raw = raw_jobqueue if isinstance(raw_jobqueue, dict) else {}
    errors = []
    try:
        cluster["scheduler"] = _scheduler_check("cluster.scheduler", cluster.get("scheduler", "local"))
    except ConfigError as exc:
        return [str(exc)]
    if kind(cluster) != "jobqueue":
        return errors
    system = cluster["scheduler"]
    try:
        import dask
        import dask_jobqueue  # noqa: F401
    except ImportError:
        return [f"cluster.scheduler = {system!r} needs dask-jobqueue (pip install dask-jobqueue)"]
    for key in ("cores", "memory"):
        if key not in raw and jobqueue.get(key) is None and dask.config.get(f"jobqueue.{system}.{key}", None) is None:
            errors.append(f"jobqueue.{key} is required for cluster.scheduler = {system!r} (in [jobqueue], or "
                          f"Dask's jobqueue.{system}.{key} config)")
    cores, gpus, procs = jobqueue.get("cores"), jobqueue.get("gpus_per_job", 0), jobqueue.get("processes", 0)
    if isinstance(cores, int) and isinstance(procs, int) and procs > cores:
        errors.append(f"jobqueue.processes = {procs} is more than jobqueue.cores = {cores}")
    if isinstance(cores, int) and isinstance(gpus, int) and gpus > cores:
        errors.append(f"jobqueue.gpus_per_job = {gpus} is more than jobqueue.cores = {cores} (a worker per GPU "
                      "needs a core)")
    if gpus and system != "slurm" and not jobqueue.get("job_extra"):
        errors.append(f"jobqueue.gpus_per_job = {gpus} on {system}: name the GPU request in jobqueue.job_extra "
                      "(its syntax is site-specific outside Slurm)")
    return errors


# ------------------------------------------------------------------ cluster set-up
def local_gpus() -> int:
    """The CUDA devices Warp sees on this host (0 without a driver)."""
    from ..device import available_devices

    return sum(1 for d in available_devices() if str(d).startswith("cuda"))


@contextlib.contextmanager
def client(cluster: dict, jobqueue: dict, want_gpu: bool = True, log=print, allowed_failures: int = 3):
    """A dask.distributed Client for the [cluster] / [jobqueue] options, and facts about the workers:
    yields (client, info) with info = dict(kind, gpu, pin_gpu, workers, description). A LocalCluster
    or a batch-system cluster started here is closed on exit; a joined cluster is left running.

    allowed_failures: how often a task may lose its worker before it counts as failed (Dask's
    distributed.scheduler.allowed-failures, for a scheduler started here).
    """
    import dask
    from distributed import Client

    how = kind(cluster)
    info = dict(kind=how, gpu=False, pin_gpu=False)
    if how == "address":
        c = Client(cluster["scheduler"], timeout=f"{cluster['timeout']}s")
        try:
            c.wait_for_workers(1, timeout=cluster["timeout"])
            counts = c.run(_cuda_count)
            info.update(gpu=want_gpu and any(counts.values()), workers=len(counts),
                        description=f"the cluster at {cluster['scheduler']} ({len(counts)} workers)")
            yield c, info
        finally:
            c.close()
        return
    scheduler_config = {"distributed.scheduler.allowed-failures": allowed_failures}
    if how == "jobqueue":
        with dask.config.set(scheduler_config):
            jc = make_jobqueue_cluster(cluster, jobqueue)
        try:
            gpus = jobqueue.get("gpus_per_job", 0)
            jobs = jobqueue["jobs"]
            if jobqueue["adapt"]:
                jc.adapt(minimum_jobs=0, maximum_jobs=jobs)
            else:
                jc.scale(jobs=jobs)
            info.update(gpu=gpus > 0, pin_gpu=gpus > 1, workers=jobs * max(gpus, 1),
                        description=f"{cluster['scheduler']} jobs ({jobs}{' at most' if jobqueue['adapt'] else ''}, "
                                    f"{gpus} GPU each)" if gpus else f"{cluster['scheduler']} jobs ({jobs})")
            with Client(jc) as c:
                yield c, info
        finally:
            jc.close()
        return
    # local
    n_gpu = local_gpus() if cluster["gpu"] is not False and want_gpu else 0
    if cluster["gpu"] is True and n_gpu == 0:
        raise ConfigError("cluster.gpu = true, but Warp sees no CUDA device on this host")
    dash = cluster["dashboard"] or None
    kw = dict(threads_per_worker=1, dashboard_address=dash, host="127.0.0.1")
    with dask.config.set(scheduler_config):
        if n_gpu:
            n = cluster["workers"] or n_gpu
            try:
                from dask_cuda import LocalCUDACluster

                lc = LocalCUDACluster(n_workers=min(n, n_gpu), **kw)
                info.update(gpu=True, pin_gpu=False, workers=min(n, n_gpu),
                            description=f"a LocalCUDACluster ({min(n, n_gpu)} workers, one per GPU)")
            except Exception as exc:  # no (working) dask-cuda: one worker per GPU, each task pinned to cuda:<index>
                from distributed import LocalCluster

                why = ("dask-cuda is not installed (pip install dask-cuda)" if isinstance(exc, ImportError)
                       else f"dask-cuda's LocalCUDACluster failed ({type(exc).__name__}: {exc})")
                log(f"{why}: one worker per GPU, pinned by index")
                lc = LocalCluster(n_workers=min(n, n_gpu), processes=True, **kw)
                info.update(gpu=True, pin_gpu=True, workers=min(n, n_gpu),
                            description=f"a LocalCluster ({min(n, n_gpu)} workers, one per GPU)")
        else:
            from distributed import LocalCluster

            n = cluster["workers"] or _cpu_count()
            lc = LocalCluster(n_workers=n, processes=True, **kw)
            info.update(workers=n, description=f"a LocalCluster ({n} CPU workers)")
    try:
        with Client(lc) as c:
            yield c, info
    finally:
        lc.close()


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _cuda_count() -> int:
    try:
        return local_gpus()
    except Exception:  # a worker without warpfdem answers later, with its task's error
        return 0


def jobqueue_kwargs(cluster: dict, jobqueue: dict) -> dict:
    """The keyword arguments of dask-jobqueue's <System>Cluster for [jobqueue] (the keys given there)."""
    system = cluster["scheduler"]
    jq = jobqueue
    kw = {}
    for ours, theirs in (("queue", "queue"), ("walltime", "walltime"), ("memory", "memory"),
                         ("interface", "interface"), ("local_directory", "local_directory"),
                         ("log_directory", "log_directory"), ("python", "python")):
        if jq.get(ours) is not None:
            kw[theirs] = jq[ours]
    if jq.get("account") is not None:
        kw["account" if system in ("slurm", "pbs") else "project"] = jq["account"]
    cores = jq.get("cores")
    gpus = jq.get("gpus_per_job", 0)
    extra = list(jq.get("job_extra", []))
    if gpus:
        # one single-threaded worker per GPU; the job still asks for every core
        kw["cores"], kw["processes"] = gpus, gpus
        if cores is not None:
            if system == "slurm":
                kw["job_cpu"] = cores
            elif system == "lsf":
                kw["ncpus"] = cores
            else:
                kw["resource_spec"] = f"select=1:ncpus={cores}" + (f":mem={_pbs_mem(jq['memory'])}"
                                                                   if jq.get("memory") else "")
        if system == "slurm":
            extra.append(f"--gres=gpu:{gpus}")
    elif cores is not None:
        kw["cores"] = cores
        kw["processes"] = jq.get("processes") or cores  # one single-threaded worker per core
    elif jq.get("processes"):
        kw["processes"] = jq["processes"]
    if extra:
        kw["job_extra_directives"] = extra
    if jq.get("prologue"):
        kw["job_script_prologue"] = list(jq["prologue"])
    kw["job_name"] = jq.get("job_name") or "warpfdem"
    kw["scheduler_options"] = {"dashboard_address": cluster["dashboard"] or None}
    return kw


def _pbs_mem(text: str) -> str:
    from dask.utils import parse_bytes

    return f"{max(1, parse_bytes(text) // 2 ** 20)}MB"


def make_jobqueue_cluster(cluster: dict, jobqueue: dict, dry_run: bool = False):
    """The dask-jobqueue cluster object (it starts a scheduler here; no job is submitted until scaled).
    dry_run: the scheduler listens on the loopback only (its address in the script is a placeholder)."""
    import dask_jobqueue

    cls = dict(slurm=dask_jobqueue.SLURMCluster, pbs=dask_jobqueue.PBSCluster,
               lsf=dask_jobqueue.LSFCluster)[cluster["scheduler"]]
    kw = jobqueue_kwargs(cluster, jobqueue)
    if dry_run:
        kw["scheduler_options"] = dict(kw["scheduler_options"], host="127.0.0.1")
        kw.pop("interface", None)
    try:
        return cls(**kw)
    except ValueError as exc:  # e.g. cores/memory missing from both [jobqueue] and Dask's config
        raise ConfigError(f"[jobqueue]: {exc}") from None


def job_script(cluster: dict, jobqueue: dict) -> str:
    """The batch script dask-jobqueue would submit for one job (nothing is submitted; the scheduler
    address in it is a loopback placeholder: the real one is this host's when the sweep runs)."""
    jc = make_jobqueue_cluster(cluster, jobqueue, dry_run=True)
    try:
        return jc.job_script()
    finally:
        jc.close()
