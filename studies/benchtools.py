"""Helpers shared by the benchmark scripts in studies/: honest timing, launch recording, provenance."""
import os
import platform
import re
import subprocess
import time

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))


def sync(device):
    wp.synchronize_device(device)


def time_once(fn, device):
    """Wall time [s] of fn() with the device synchronised before and after."""
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - t0


def record_launches(fn):
    """The wp.launch calls that fn() makes, recorded instead of launched (to time each kernel alone)."""
    calls = []
    real = wp.launch

    def fake(kernel, dim=None, inputs=(), outputs=(), device=None, **kw):
        calls.append(dict(kernel=kernel, dim=dim, inputs=list(inputs), outputs=list(outputs), device=device,
                          block_dim=kw.get("block_dim", 256)))

    wp.launch = fake
    try:
        fn()
    finally:
        wp.launch = real
    return calls


def kernel_name(key, names):
    """The first of `names` contained in a kernel's key (keys carry factory and hash parts)."""
    for name in names:
        if name in key:
            return name
    return key


def device_description(device):
    """(name, details) of a Warp device for the result tables."""
    if device.is_cuda:
        return device.name, dict(arch=getattr(device, "arch", None), sm_count=getattr(device, "sm_count", None),
                                 total_memory_gib=round(getattr(device, "total_memory", 0) / 2 ** 30, 1))
    name = platform.processor() or "CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return name, dict(cores=os.cpu_count(), note="Warp's CPU backend runs each launch on one thread")


def provenance(device, argv=None) -> dict:
    """Where and how a result was measured: device (name, kind, alias, details), versions, commit, date, command."""
    import datetime
    import sys

    import warpfdem

    name, info = device_description(device)
    args = list(argv if argv is not None else sys.argv[1:])
    return dict(device=name, device_kind="cuda" if device.is_cuda else "cpu", device_alias=str(device),
                device_info=info, warp_version=wp.config.version, warpfdem_version=warpfdem.__version__,
                git_commit=git_commit(), python=platform.python_version(), platform=platform.platform(),
                date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"),
                command=" ".join([os.path.basename(sys.argv[0])] + args))


def slug(text):
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def git_commit():
    """Short commit of the tree (BENCH_GIT_COMMIT where the tree has no .git, e.g. a GPU host)."""
    if os.environ.get("BENCH_GIT_COMMIT"):
        return os.environ["BENCH_GIT_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True,
                             timeout=10)
        return out.stdout.strip() or None
    except Exception:
        return None


def write_results(doc, out_dir, merge, sort_key, markdown):
    """Write <device>-<date>.json and .md into out_dir; returns (json path, markdown text).

    An earlier file of the same device and date is merged in: merge(old, doc) keeps the
    old runs this run did not redo (each benchmark knows what "the same run" means).
    """
    import json

    os.makedirs(out_dir, exist_ok=True)
    base = f"{'cpu' if doc['device_kind'] == 'cpu' else slug(doc['device'])}-{doc['date']}"
    path = os.path.join(out_dir, base + ".json")
    if os.path.exists(path):
        try:
            with open(path) as f:
                old = json.load(f)
            if old.get("device") == doc["device"]:
                merge(old, doc)
        except (OSError, ValueError, KeyError):
            pass
    doc["runs"].sort(key=sort_key)
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
    md = markdown(doc)
    with open(os.path.join(out_dir, base + ".md"), "w") as f:
        f.write(md)
    return path, md
