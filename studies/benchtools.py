"""Helpers shared by the benchmark scripts in studies/: honest timing, launch recording, provenance."""
import ctypes
import json
import math
import os
import platform
import re
import subprocess
import time

import numpy as np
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


def measure(fn_units, unit_items, device, target, repeats, max_units=None):
    """Median seconds per item of fn_units(k) (k units of unit_items items each).

    One warm call of one unit estimates the cost; k is chosen so a repeat takes about
    `target` seconds. Returns (seconds per item, items per repeat, samples per item).
    """
    t1 = time_once(lambda: fn_units(1), device)
    k = max(1, int(math.ceil(target / max(t1, 1e-9))))
    if max_units is not None:
        k = max(1, min(k, max_units))
    samples = [time_once(lambda: fn_units(k), device) / (k * unit_items) for _ in range(repeats)]
    return float(np.median(samples)), k * unit_items, samples


def graph_of(device, launch_fn, n):
    """A CUDA graph of n calls of launch_fn()."""
    with wp.ScopedCapture(device=device) as cap:
        for _ in range(n):
            launch_fn()
    return cap.graph


def per_launch(launch, device, unit, target, repeats):
    """(median seconds per launch, launches per repeat, samples per launch) of launch().

    On CUDA replayed from a graph of `unit` launches; on the CPU launched one at a time.
    One launch first, outside any capture, loads the kernels' modules.
    """
    launch()
    sync(device)
    if device.is_cuda:
        g = graph_of(device, launch, unit)
        return measure(lambda k: [wp.capture_launch(g) for _ in range(k)], unit, device, target, repeats)
    return measure(lambda k: [launch() for _ in range(k)], 1, device, target, repeats)


def cuda_resources(kernel, device, block_dim):
    """Registers per thread and local (spill) bytes of a kernel's loaded CUDA function; {} on the CPU.

    split_step sits near a cliff here: above 128 registers only one block of 256 threads
    fits on an SM and the kernel ran 1.7x slower (H100, session 6), so bench_core reports
    these numbers with each kernel's time.
    """
    if not device.is_cuda:
        return {}
    try:
        hooks = kernel.module.load(device, block_dim).get_kernel_hooks(kernel)
        driver = ctypes.CDLL("libcuda.so.1")
        out = {}
        for name, attribute in (("registers", 4), ("local_bytes", 3)):  # CU_FUNC_ATTRIBUTE_NUM_REGS, _LOCAL_SIZE_BYTES
            value = ctypes.c_int()
            if driver.cuFuncGetAttribute(ctypes.byref(value), attribute, ctypes.c_void_p(hooks.forward)) == 0:
                out[name] = value.value
        return out
    except (OSError, AttributeError, TypeError):  # no driver library, or another Warp's hooks
        return {}


def kernel_breakdown(record, device, unit, target, repeats, saved=(), before=None, prologue=None, replace=None):
    """Each kernel launched by record() timed alone (per_launch), on the state it finds.

    saved: arrays restored after each kernel's timing (the kernels advance the state);
    before(kernel key): called before a kernel is timed; prologue(kernel key): None, or a
    function run before each of that kernel's timed launches (inside the timing);
    replace(kernel): the kernel to time in its place (the same arguments; e.g. compiled with
    other options). Returns a list of dict(kernel (the recorded key), dim, us_per_launch,
    launches, share, and on CUDA registers and local_bytes: see cuda_resources).
    """
    calls = record_launches(record)
    saved = snapshot(saved)
    breakdown = []
    for c in calls:
        if before is not None:
            before(c["kernel"].key)
        pre = prologue(c["kernel"].key) if prologue is not None else None
        kernel = replace(c["kernel"]) if replace is not None else c["kernel"]

        def launch(c=c, pre=pre, kernel=kernel):
            if pre is not None:
                pre()
            wp.launch(kernel, dim=c["dim"], inputs=c["inputs"], outputs=c["outputs"], device=c["device"],
                      block_dim=c["block_dim"])
        t_k, n_k, _ = per_launch(launch, device, unit, target, repeats)
        breakdown.append(dict(kernel=c["kernel"].key, dim=int(c["dim"]), us_per_launch=t_k * 1e6,
                              launches=n_k, **cuda_resources(kernel, device, c["block_dim"])))
        restore(saved)
    s_sum = sum(b["us_per_launch"] for b in breakdown)
    for b in breakdown:
        b["share"] = b["us_per_launch"] / s_sum if s_sum > 0 else float("nan")
    return breakdown


def contact_hooks(contact, state, dt):
    """(before, prologue) for kernel_breakdown of Contact.launch's fast-mode kernels.

    screen_couples appends to a list whose counter Contact.launch zeroes first: each timed
    launch zeroes it too (a memset, inside the timing). touching_couples works through what
    the screen listed: before it is timed, the screen runs once for real (the recording
    faked every launch, so the list is empty then).
    """
    def screen_inputs():
        return [c for c in record_launches(lambda: contact.launch(state, dt)) if "screen_couples" in c["kernel"].key][0]

    def before(key):
        if "touching_couples" in key:
            c = screen_inputs()
            contact.touch_count.zero_()
            wp.launch(c["kernel"], dim=c["dim"], inputs=c["inputs"], device=c["device"])

    def prologue(key):
        return contact.touch_count.zero_ if "screen_couples" in key else None
    return before, prologue


def step_breakdown(solver, state, device, unit, target, repeats):
    """kernel_breakdown of one Solver step, with the dynamic state restored after each kernel."""
    saved = [state.u, state.v, state.joint_force, state.f_contact]
    contact_before, prologue = None, None
    if solver.contact is not None:  # contact kernels alone advance the slip histories
        saved += [solver.contact.slip, solver.contact.joint_slip]
        contact_before, prologue = contact_hooks(solver.contact, state, solver.dt)

    def before(key):
        if "split_step" in key:
            # alone, split_step would integrate against frozen joint forces: the triangles
            # would drift apart without bound. Zero them (same code path, bounded motion).
            state.joint_force.zero_()
            state.f_contact.zero_()
        if contact_before is not None:
            contact_before(key)
    return kernel_breakdown(lambda: solver._launch_step(state), device, unit, target, repeats, saved, before, prologue)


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


def snapshot(arrays):
    """Copies of arrays, for restore() after timing kernels that advance them."""
    return [(a, wp.clone(a)) for a in arrays]


def restore(saved):
    for a, copy in saved:
        wp.copy(a, copy)


def dump_rows(device, rows, out):
    """A side study's rows, with provenance(device), as JSON at out."""
    with open(out, "w") as f:
        json.dump(dict(provenance(device), rows=rows), f, indent=1)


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


def loading_overrides(name: str) -> list:
    """--set strings of a platen speed programme "constant" | "two_speed[:f=F][:q=Q]" (test.loading; f sets
    test.fast_factor, q test.quasi_static_from), either with ":b=N" (solver.contact_breakage_chunks): the
    spelling the lab_ucs, speed_error and loading_programme studies take on their command lines."""
    parts = name.split(":")
    keys = dict(f="test.fast_factor", q="test.quasi_static_from", b="solver.contact_breakage_chunks")
    return [f'test.loading="{parts[0]}"'] + [f"{keys[k]}={v}" for k, v in (p.split("=") for p in parts[1:])]
