"""Time per run.h5 append of warpfdem.io.RunWriter: a history batch and one snapshot.

    python studies/run_file/bench_appends.py [N_SIDE ...]      # default 32 91

An exploded split mesh of 2 N_SIDE^2 triangles (3 nodes each, one joint per triangle;
32 -> 2048 triangles / 6144 nodes, 91 -> 16562 triangles / 49686 nodes), float32 fields
as a float32 run writes them, 25 history columns, batches of 10 rows; no XDMF (its side
files are the same before and after). Prints the median ms per append over REPS appends.
To compare with another checkout, run it with PYTHONPATH=<that checkout>.
"""
import os
import statistics
import sys
import tempfile
import time

import numpy as np

from warpfdem.io import RunWriter

REPS = 50


def mesh(n_side):
    tri = np.arange(3 * 2 * n_side * n_side).reshape(-1, 3)
    X = np.random.default_rng(0).random((len(tri) * 3, 2))
    nj = len(tri)
    je = np.stack([np.arange(nj), np.zeros(nj, int), (np.arange(nj) + 1) % nj, np.ones(nj, int)], 1)
    jn = np.stack([3 * je[:, 0], 3 * je[:, 0] + 1, 3 * je[:, 2] + 1, 3 * je[:, 2] + 2], 1)
    return dict(points=X, triangles=tri, joint_nodes=jn, joint_edges=je, plane="strain")


def bench(n_side, reps=REPS, rows_per_batch=10, ncols=25):
    m = mesh(n_side)
    n, nt, nj = len(m["points"]), len(m["triangles"]), len(m["joint_nodes"])
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as d:
        path = os.path.join(d, "run.h5")
        w = RunWriter(path, m, dict(case="bench"), xdmf=False, flush_seconds=1e9)
        cols = [f"c{i}" for i in range(ncols)]
        th, ts = [], []
        u = np.zeros((n, 2), np.float32)
        s = np.zeros((nt, 3), np.float32)
        dmg, js, mr = np.zeros((nj, 3), np.float32), np.zeros(nj, np.int8), np.zeros(nj, np.float32)
        k = 0
        for r in range(reps):
            for _ in range(rows_per_batch):
                w.append_history({c: (k if i == 0 else float(k)) for i, c in enumerate(cols)})
                k += 1
            t0 = time.perf_counter()
            w.flush_history()
            th.append(time.perf_counter() - t0)
            u[:] = r
            t0 = time.perf_counter()
            w.write_snapshot(r, 1e-6 * r, u, s, dmg, js, mr)
            ts.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        w.close()
        tc = time.perf_counter() - t0
        size = os.path.getsize(path)
    print(f"{nt:6d} triangles {n:6d} nodes: history batch ({rows_per_batch} rows x {ncols} columns) "
          f"{1e3 * statistics.median(th):6.2f} ms, snapshot {1e3 * statistics.median(ts):6.2f} ms, "
          f"close {1e3 * tc:5.1f} ms, file {size / 1e6:5.1f} MB", flush=True)


if __name__ == "__main__":
    for a in sys.argv[1:] or ["32", "91"]:
        bench(int(a))
