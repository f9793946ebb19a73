#!/usr/bin/env python3
"""Where a step kernel spends its time on the CPU: a sampled profile of Warp's JIT code.

Warp's CPU kernels are compiled in process and loaded into anonymous executable memory,
so `perf report` has no symbols for them (and a virtual machine often has no hardware
counters). This script runs one kernel of the bench_core scene in a loop under
`perf record -e cpu-clock`, dumps the small executable mappings of its own process, and
attributes the sampled instruction addresses to the disassembly of the mapping that holds
most of them (objdump of the raw bytes). Out come the instruction-level histogram and the
time per 256-byte stretch of code: where the dependency chains stall (a sample lands just
after the slow instruction). That is how session 6 found the stride arithmetic of a 2-D
argument, the sqrt + division chain of the joint frame and the vector divisions of the
damped update.

    python3 studies/bench_core/cpu_profile.py joint_forces            # 2e4 triangles, 4 s
    python3 studies/bench_core/cpu_profile.py split_step --size 2e5 --seconds 6
    python3 studies/bench_core/cpu_profile.py reference               # the CST-only kernel

Writes <out>/<kernel>.txt (the summary, then every sampled instruction in code order) and
prints the summary. Needs `perf` and `objdump` on PATH; Linux x86-64 only.
"""

import argparse
import collections
import ctypes
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))


def run_kernel(name, size, seconds, dump_dir):
    """The child process: build the scene, dump the executable mappings, loop the kernel."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    import bench_core
    import benchtools

    device = wp.get_device("cpu")
    model, solver, state, _ = bench_core.build(size, device, "float32", True)
    solver.step(state, 5)
    if name == "reference":
        call = dict(kernel=bench_core.reference_kernel(wp.float32), dim=model.n_split, block_dim=1, outputs=[],
                    inputs=bench_core.reference_inputs(model, solver, state, wp.float32))
    else:
        calls = [c for c in benchtools.record_launches(lambda: solver._launch_step(state)) if name in c["kernel"].key]
        if not calls:
            raise SystemExit(f"no kernel named like {name!r} in the intact step")
        call = calls[0]
    saved = benchtools.snapshot([state.u, state.v, state.joint_force])

    def launch():
        wp.launch(call["kernel"], dim=call["dim"], inputs=call["inputs"], outputs=call["outputs"],
                  device=device, block_dim=call["block_dim"])

    launch()  # compile and load before the mappings are dumped
    with open(f"/proc/{os.getpid()}/maps") as f:
        for line in f:
            p = line.split()
            if len(p) == 5 and p[1] == "r-xp":  # anonymous and executable: JIT code
                lo, hi = (int(x, 16) for x in p[0].split("-"))
                if hi - lo <= 1 << 20:
                    with open(os.path.join(dump_dir, f"{lo:x}.bin"), "wb") as out:
                        out.write(ctypes.string_at(lo, hi - lo))
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        for _ in range(10):
            launch()
        n += 10
        if name == "split_step":  # alone it integrates against frozen joint forces: keep it bounded
            benchtools.restore(saved)
            state.joint_force.zero_()
    per = (time.perf_counter() - t0) / n
    print(f"{name}: {per * 1e6:.1f} us per launch under perf, {per * 1e9 / call['dim']:.1f} ns per thread, "
          f"{call['dim']} threads", flush=True)


def annotate(ips, dump_dir, out_path, top, header):
    regions = []
    for f in os.listdir(dump_dir):
        if not f.endswith(".bin"):
            continue
        lo = int(f[:-4], 16)
        regions.append((lo, lo + os.path.getsize(os.path.join(dump_dir, f)), f))
    counts = {r: collections.Counter() for r in regions}
    for ip in ips:
        for r in regions:
            if r[0] <= ip < r[1]:
                counts[r][ip - r[0]] += 1
                break
    region = max(regions, key=lambda r: sum(counts[r].values()))
    hist = counts[region]
    total = sum(hist.values())
    if total == 0:
        raise SystemExit("no samples in the JIT code (is perf allowed to sample this process?)")
    asm = subprocess.run(["objdump", "-D", "-b", "binary", "-m", "i386:x86-64", "--no-show-raw-insn",
                          os.path.join(dump_dir, region[2])], capture_output=True, text=True, check=True).stdout
    rows = []
    for line in asm.splitlines():
        m = re.match(r"\s+([0-9a-f]+):\s+(.*)", line)
        if m:
            off = int(m.group(1), 16)
            rows.append((off, hist.get(off, 0), m.group(2)))
    chunks = collections.Counter()
    for off, n in hist.items():
        chunks[off // 256 * 256] += n
    summary = [header, "", f"{total} samples in the kernel's code ({100 * total / max(len(ips), 1):.0f} % of all)", "",
               "share of samples per 256 bytes of code:"]
    summary += [f"  {off:6x}  {100 * n / total:5.1f} %" for off, n in sorted(chunks.items()) if n / total >= 0.005]
    summary += ["", f"the {top} hottest instructions (a sample lands on the instruction after a stall):"]
    summary += [f"  {100 * n / total:5.1f} %  {off:6x}: {text}" for off, n, text in sorted(rows, key=lambda r: -r[1])[:top]]
    with open(out_path, "w") as f:
        f.write("\n".join(summary) + "\n\nthe instructions that were sampled, in code order (the path the kernel ran):\n\n"
                + "\n".join(f"{n:7d} {100 * n / total:5.1f} % {off:6x}: {t}" for off, n, t in rows if n) + "\n")
    return "\n".join(summary)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("kernel", help="joint_forces, split_step, advance_clock (the intact step's kernels) or reference")
    p.add_argument("--size", type=float, default=2e4, help="triangles of the bench_core scene")
    p.add_argument("--seconds", type=float, default=4.0, help="time the kernel loops under perf")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", default=os.path.join(HERE, "results", "cpu_profile"))
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return run_kernel(args.kernel, args.size, args.seconds, args.child)
    for tool in ("perf", "objdump"):
        if shutil.which(tool) is None:
            raise SystemExit(f"{tool} is not on PATH")
    os.makedirs(args.out, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "perf.data")
        child = [sys.executable, os.path.abspath(__file__), args.kernel, "--size", str(args.size),
                 "--seconds", str(args.seconds), "--child", tmp]
        subprocess.run(["perf", "record", "-q", "-e", "cpu-clock", "-c", "100000", "-o", data, "--"] + child, check=True)
        script = subprocess.run(["perf", "script", "-i", data, "-F", "ip"], capture_output=True, text=True, check=True)
        ips = [int(x, 16) for x in script.stdout.split()]
        out_path = os.path.join(args.out, f"{args.kernel}.txt")
        from benchtools import git_commit  # imports warp: after the child, so its banner comes once

        header = (f"{args.kernel}, bench_core intact scene, {args.size:.0f} triangles, float32, Warp CPU backend; "
                  f"commit {git_commit()}, {time.strftime('%Y-%m-%d')}; perf cpu-clock every 100 us for {args.seconds} s")
        print(annotate(ips, tmp, out_path, args.top, header))
        print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
