"""Run output: run.h5 written incrementally, an XDMF view of it for ParaView, history.csv.

run.h5 layout (format "warpfdem-run", version 1)::

    /                 attributes: the run's `attrs` (dicts and lists JSON-encoded, their names
                      in "json_attrs"), format, format_version, created, plane, complete (0/1)
    /mesh             points (n, 2) float64 [m] reference coordinates (the split mesh is
                      "exploded": split triangles own their nodes), triangles (m, 3) int32,
                      tri_kind (0 split, 1 continuous, 2 rigid), tri_body, tri_material,
                      tri_poisson (Poisson's ratio, for sigma_zz in plane strain),
                      joint_nodes (nj, 4), joint_edges (nj, 4) = (tri_a, edge_a, tri_b, edge_b)
    /history          one resizable 1-D dataset per scalar column (int64 or float64); the
                      columns are fixed by the first row; "_row" is the commit marker
    /snapshots        resizable datasets with a leading time axis: time (k,) [s], step (k,),
                      displacement (k, n, 2) [m], stress (k, m, 3) xx, yy, xy [Pa] (tension
                      positive), damage (k, nj) (largest of the 3 integration points),
                      joint_state (k, nj) int8 (0 intact, 1 Mode I, 2 Mode II, 3 mixed),
                      mode_ratio (k, nj); "step" is written last and is the commit marker (fill
                      value -1)
    /xdmf             the frames of the XDMF view (`warpfdem.xdmf`), when it is written
    /<table>          tables stored at close (e.g. a lab run's /crack_events), one 1-D
                      dataset per column

Units and conventions are in the file: every dataset of /mesh, /history (where the run
says them: the root attribute `history_units`, which the lab layer writes), /snapshots and
the tables (`<table>_units` or, for /crack_events, `crack_event_units` in the root
attributes) has a `units` attribute ("" = dimensionless: counts, ratios, indices); the
stress has `sign_convention` "tension positive" and `components`, joint_state `values`;
/history carries `units` (a JSON dict) and the run's `sign_convention` (the lab layer's
says the lab curves are compression positive). `Run.history_frame()` is the history as a
pandas DataFrame with its units in `df.attrs["units"]`.

Every dataset with stored data carries a Fletcher-32 checksum (the XDMF view's virtual
datasets read through the checksummed /snapshots): `read_run` raises RunFileError naming
the file and the dataset when stored bytes changed, instead of returning wrong numbers. The
file is written in the HDF5 1.10 format (`h5safe.LIBVER`), which HDF5 1.10 to 2.0 read.

Crash safety. The file is not held open for the run: each append (a batch of history
rows, one snapshot) opens it, writes, flushes and closes it (`h5safe.WriteSession`), so
between appends it is an ordinary closed HDF5 file that h5py, h5dump, HDFView and
ParaView open, also after a kill (the cost per append: studies/run_file/README.md).
Inside an append the file is in SWMR (single-writer/multiple-reader) mode, in which HDF5
writes metadata in an order that keeps the file consistent at every instant: a SIGKILL
in the middle of an append leaves the appends before it intact, under an "open for
writing" mark that `recover` clears (what `h5clear -s` does; `read_run` does it when the
writer is dead). Dataset creation (the first history row, the first snapshot), close()
and the reopen of a resumed run are short non-SWMR sessions, and a snapshot append with
the XDMF view starts with a short non-SWMR part that creates the snapshot's frame, in a
group nothing listed depends on (`warpfdem.xdmf`). The writer holds an
exclusive lock on `<run.h5>.lock` for its lifetime, which the kernel releases when the
process dies: that tells a live writer (mid-append: read in SWMR mode, or retried) from a
dead one (recovered).

A full disk (or any write error) is a RunFileError with a one-line message naming the
file; what earlier appends wrote stays readable, and no temporary file is left (see
`warpfdem.h5safe`, which also explains why HDF5 is never let near the full disk). The
writer is then closed without further writes.

The XDMF view (`<stem>.xdmf` over datasets in run.h5, for ParaView, VTK, pyvista and
meshio's TimeSeriesReader) is `warpfdem.xdmf`; `write_xdmf` (re)writes it for an existing
run.h5.
"""
from __future__ import annotations

import csv
import datetime as _dt
import io as _io
import json
import os
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field

import h5py
import numpy as np

from .h5safe import (FLAG_SWMR_WRITE, LIBVER, RESERVE_MARGIN, RunFileError, WriteSession, _reason, recover,
                     release_lock, status_flags, take_lock, write_atomic, writer_alive)
from . import xdmf as _xdmf
from .xdmf import XdmfSeries, cell_fields, joint_damage, joint_fields_per_triangle, von_mises

FORMAT = "warpfdem-run"
FORMAT_VERSION = 1

#: snapshot datasets in write order ("step", the commit marker, is written last)
SNAPSHOT_FIELDS = ("displacement", "stress", "damage", "joint_state", "mode_ratio", "time", "step")
MESH_FIELDS = ("points", "triangles", "tri_kind", "tri_body", "tri_material", "tri_poisson",
               "joint_nodes", "joint_edges")
HISTORY_MARKER = "_row"

JOINT_INTACT, JOINT_MODE_I, JOINT_MODE_II, JOINT_MIXED = 0, 1, 2, 3

#: a reader retries this long [s] while a live writer is inside an append (or rewriting a chunk it reads)
READ_RETRY_SECONDS = 5.0

#: the `units` attribute of each dataset ("" = dimensionless: counts, ratios, indices)
MESH_UNITS = dict(points="m", triangles="", tri_kind="", tri_body="", tri_material="", tri_poisson="",
                  joint_nodes="", joint_edges="")
SNAPSHOT_UNITS = dict(displacement="m", stress="Pa", damage="", joint_state="", mode_ratio="", time="s", step="")
#: other attributes of datasets, by path
DATASET_NOTES = {
    "mesh/points": dict(components="x, y"),
    "mesh/tri_kind": dict(values="0 split, 1 continuous, 2 rigid"),
    "mesh/joint_nodes": dict(description="(a0, a1, b0, b1): side A's edge a0-a1, side B's b0-b1 (X[a0] = X[b1])"),
    "mesh/joint_edges": dict(description="(tri_a, edge_a, tri_b, edge_b)"),
    "snapshots/displacement": dict(components="x, y"),
    "snapshots/stress": dict(components="xx, yy, xy", sign_convention=_xdmf.FIELD_SIGN_CONVENTION),
    "snapshots/damage": dict(description="largest damage of the joint's integration points, 0 to 1"),
    "snapshots/joint_state": dict(values=_xdmf.JOINT_STATE_VALUES),
}

__all__ = ["FORMAT", "FORMAT_VERSION", "SNAPSHOT_FIELDS", "MESH_FIELDS", "HISTORY_MARKER", "JOINT_INTACT",
           "JOINT_MODE_I", "JOINT_MODE_II", "JOINT_MIXED", "RunFileError", "RunWriter", "Run", "read_run", "recover",
           "status_flags", "writer_alive", "mesh_arrays", "von_mises", "joint_fields_per_triangle", "cell_fields",
           "XdmfSeries", "write_xdmf", "write_history_csv", "read_history_csv", "MESH_UNITS", "SNAPSHOT_UNITS"]


# ------------------------------------------------------------------------------ helpers
def _numpy(a):
    """A host numpy array from numpy or a Warp array."""
    if hasattr(a, "numpy") and not isinstance(a, np.ndarray):
        a = a.numpy()
    return np.asarray(a)


def _float_dtype(a) -> np.dtype:
    return np.dtype(np.float32) if np.asarray(a).dtype == np.float32 else np.dtype(np.float64)


def _encode_attr(value):
    """(value for h5py, is_json)."""
    if isinstance(value, (dict, list, tuple)) or value is None:
        return json.dumps(value, default=_json_default), True
    if isinstance(value, (np.generic,)):
        return value.item(), False
    return value, False


def _set_attrs(h5attrs, attrs: dict):
    """Write attrs into an HDF5 attribute set, keeping its "json_attrs" list (the names stored as JSON) true."""
    names = set(json.loads(h5attrs["json_attrs"])) if "json_attrs" in h5attrs else set()
    for k, v in attrs.items():
        v, is_json = _encode_attr(v)
        if k in h5attrs:
            del h5attrs[k]
        h5attrs[k] = v
        names.add(k) if is_json else names.discard(k)
    if names or "json_attrs" in h5attrs:
        h5attrs["json_attrs"] = json.dumps(sorted(names))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _decode_attrs(h5attrs) -> dict:
    json_names = set(json.loads(h5attrs["json_attrs"])) if "json_attrs" in h5attrs else set()
    out = {}
    for k, v in h5attrs.items():
        if k == "json_attrs":
            continue
        if isinstance(v, bytes):
            v = v.decode()
        if k in json_names:
            v = json.loads(v)
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def mesh_arrays(model) -> dict:
    """The /mesh arrays of a warpfdem Model (or a dict holding them already)."""
    if isinstance(model, dict):
        mesh = {k: np.asarray(model[k]) for k in MESH_FIELDS if k in model}
        m = len(mesh["triangles"])
        mesh.setdefault("tri_kind", np.zeros(m, np.int32))
        mesh.setdefault("tri_body", np.zeros(m, np.int32))
        mesh.setdefault("tri_material", np.zeros(m, np.int32))
        mesh.setdefault("tri_poisson", np.full(m, 0.25))
        mesh.setdefault("joint_nodes", np.zeros((0, 4), np.int32))
        mesh.setdefault("joint_edges", np.zeros((0, 4), np.int32))
        plane = model.get("plane", "strain")
    else:
        h = model.layout
        nu = np.array([mat.poisson_ratio for mat in model.materials] or [0.0])
        mesh = dict(points=h.X, triangles=h.tri_nodes, tri_kind=h.tri_kind, tri_body=h.tri_body,
                    tri_material=h.tri_material, tri_poisson=nu[h.tri_material],
                    joint_nodes=h.joint_nodes, joint_edges=h.joint_edges)
        plane = model.plane
    dtypes = dict(points=np.float64, tri_poisson=np.float64)
    mesh = {k: np.ascontiguousarray(v, dtype=dtypes.get(k, np.int32)) for k, v in mesh.items()}
    mesh["points"] = mesh["points"].reshape(-1, 2)
    mesh["triangles"] = mesh["triangles"].reshape(-1, 3)
    mesh["joint_nodes"] = mesh["joint_nodes"].reshape(-1, 4)
    mesh["joint_edges"] = mesh["joint_edges"].reshape(-1, 4)
    return mesh, plane


def _set_missing(h5attrs, attrs: dict):
    """_set_attrs of the attributes not there yet (an object header is rewritten only where it must be)."""
    new = {k: v for k, v in attrs.items() if k not in h5attrs}
    if new:
        _set_attrs(h5attrs, new)


def _label(f, root: dict):
    """Write the units and conventions attributes of the datasets and groups present that lack
    them (not in SWMR mode). root: the run's root attributes (history_units, sign_convention)."""
    for group, units in (("mesh", MESH_UNITS), ("snapshots", SNAPSHOT_UNITS)):
        if group not in f:
            continue
        for k, unit in units.items():
            if k in f[group]:
                _set_missing(f[group][k].attrs, dict(units=unit, **DATASET_NOTES.get(f"{group}/{k}", {})))
    if "snapshots" in f:
        _set_missing(f["snapshots"].attrs, dict(sign_convention=f"fields: stress {_xdmf.FIELD_SIGN_CONVENTION}"))
    if "history" in f:
        hg = f["history"]
        units = root.get("history_units")
        if isinstance(units, dict):
            _set_missing(hg.attrs, dict(units=units))
            for c, unit in units.items():
                if c in hg and c != HISTORY_MARKER:
                    _set_missing(hg[c].attrs, dict(units=str(unit)))
        sign = root.get("history_sign_convention", root.get("sign_convention"))
        if isinstance(sign, str):
            _set_missing(hg.attrs, dict(sign_convention=sign))


def _table_units(root: dict, name: str):
    """The units of table `name` from the root attributes: `<name>_units` (or the singular, e.g.
    crack_event_units for crack_events), a dict {column: unit}; else None."""
    for key in (f"{name}_units", f"{name[:-1]}_units" if name.endswith("s") else None):
        if key and isinstance(root.get(key), dict):
            return root[key]
    return None


def _complete_rows(marker, lengths) -> int:
    """Rows whose commit marker was written (marker >= 0) and every column holds."""
    k = min([len(marker)] + list(lengths))
    bad = np.nonzero(np.asarray(marker)[:k] < 0)[0]
    return int(bad[0]) if len(bad) else int(k)


def _checksummed(group, name, data):
    """A dataset holding `data`, with a Fletcher-32 checksum (chunked; a 0-d array cannot be)."""
    data = np.asarray(data)
    return group.create_dataset(name, data=data, fletcher32=data.ndim > 0)


def _json_size(attrs) -> int:
    return len(json.dumps(attrs or {}, default=_json_default))


# ------------------------------------------------------------------------------ writer
class RunWriter:
    """Writes run.h5 incrementally (see the module docstring); one writer per file.

    path_h5: the HDF5 file (overwritten); model: a warpfdem Model (or a dict of the /mesh
    arrays, with "plane"); attrs: root attributes (dicts and lists are JSON-encoded);
    history_columns: the history's column names (float64), to create the history at once;
    xdmf: True = `<stem>.xdmf` beside the file, a path, or False for none (then no /xdmf
    frames are written either; `write_xdmf` adds them later).

    append=True reopens an existing run.h5 of the same mesh instead (a resumed run, e.g.
    after a kill): the dead writer's write mark is cleared, the history is cut back to its
    first `keep_history` rows and the snapshots to the first `keep_snapshots` (None = every
    complete one), `attrs` are merged into the root attributes, complete is reset to 0,
    and the XDMF view is rebuilt from the kept snapshots (if it cannot be, a warning says so
    and the run goes on without it); appends then continue.

    The file is open only inside an append (`self.f` is the h5py.File of the latest one,
    closed after it). After a failed write (RunFileError) the writer writes nothing more:
    close() then only releases the lock.
    """

    def __init__(self, path_h5, model, attrs: dict | None = None, *, history_columns=None, xdmf=True,
                 chunk_rows: int = 256, append: bool = False, keep_history: int | None = None,
                 keep_snapshots: int | None = None, flush_seconds: float = 0.0):
        self.path = os.fspath(path_h5)
        self.flush_seconds = float(flush_seconds)
        self._pending = []  # history rows not yet in the file (see append_history)
        self._last_flush = time.monotonic()
        self.mesh, self.plane = mesh_arrays(model)
        self.n_nodes = len(self.mesh["points"])
        self.n_triangles = len(self.mesh["triangles"])
        self.n_joints = len(self.mesh["joint_nodes"])
        self.chunk_rows = int(chunk_rows)
        self.f = None
        self.xdmf = None  # the XdmfSeries (run.xdmf) when the view is written
        self._view = bool(xdmf)  # write the /xdmf frames with each snapshot
        self._blocks = set()  # frame blocks that exist in the file
        self._break_time = np.full(self.n_joints, np.nan)  # [s] first snapshot time each joint is broken in
        self._root = {}  # the root attributes (units of the history and the tables)
        self._snap_dtypes = None  # (displacement, stress, damage) dtypes of the snapshot datasets
        self.n_snapshots = 0
        self.n_history = 0
        self._history_cols = None  # column names, fixed by the first row
        self._history_dtypes = None
        self._history_in_file = False  # the history datasets exist in the file
        self._failed = None  # the RunFileError of a failed write
        self._closed = False
        self._lock_fd = None
        self._lock_fd = take_lock(self.path)
        try:
            if append:
                self._reopen(attrs, keep_history, keep_snapshots)
            else:
                self._create(attrs, history_columns)
            if xdmf:
                path_x = os.path.splitext(self.path)[0] + ".xdmf" if xdmf is True else os.fspath(xdmf)
                try:
                    self._start_xdmf(path_x, rebuild=append)
                except (RunFileError, OSError, RuntimeError, KeyError) as err:
                    if not append:
                        raise
                    # the view is derived data: a resumed run goes on without it rather than not at all
                    warnings.warn(f"{self.path}: the XDMF view cannot be rebuilt ({_reason(err)}); the run goes "
                                  "on without it (write_xdmf may rebuild it later)", RuntimeWarning, stacklevel=2)
                    self.xdmf, self._view, self._failed = None, False, None
        except BaseException:
            self._closed = True
            self._release_lock()
            raise

    def _create(self, attrs, history_columns):
        root = dict(format=FORMAT, format_version=FORMAT_VERSION, plane=self.plane, complete=0,
                    created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        try:
            from . import __version__
            root["warpfdem_version"] = __version__
        except ImportError:  # pragma: no cover
            pass
        root.update(attrs or {})
        if history_columns is not None:
            self._set_history_columns({c: 0.0 for c in history_columns})
        # made in memory and written by os.write + rename: a full disk leaves no partial run.h5
        buf = _io.BytesIO()
        self._root = dict(root)
        with h5py.File(buf, "w", libver=LIBVER) as f:
            _set_attrs(f.attrs, root)
            g = f.create_group("mesh")
            for k, v in self.mesh.items():
                _checksummed(g, k, v)
            f.create_group("history")
            f.create_group("snapshots")
            if self._history_cols is not None:
                self._create_history(f["history"])
                self._history_in_file = True
            if self._view:
                _xdmf.create_view_group(f, _set_attrs)
            _label(f, self._root)
        write_atomic(self.path, buf.getvalue(), "creating the run file")

    def _reopen(self, attrs, keep_history, keep_snapshots):
        """append=True: reopen, cut back and continue an existing run file (see the class docstring)."""
        if not os.path.isfile(self.path):
            raise RunFileError(f"{self.path}: no run file to append to")
        recover(self.path, force=True)  # we hold the writer lock: any earlier writer is gone

        def check(f):
            if _decode_attrs(f.attrs).get("format") != FORMAT:
                raise RunFileError(f"{self.path} is not a warpfdem run file")
            for k, v in self.mesh.items():
                if k not in f["mesh"] or not np.array_equal(_get(f["mesh"][k]), v):
                    raise RunFileError(f"{self.path}: its mesh ({k}) differs from the model's; not appending")
            hg, sg = f["history"], f["snapshots"]
            cols = json.loads(hg.attrs["columns"]) if HISTORY_MARKER in hg else None
            have_h = _complete_rows(_get(hg[HISTORY_MARKER]), [len(hg[c]) for c in cols]) if cols else 0
            dtypes = [hg[c].dtype for c in cols] if cols else None
            have_s = _complete_rows(_get(sg["step"]), [len(sg[c]) for c in SNAPSHOT_FIELDS]) if "step" in sg else 0
            sdt = tuple(sg[c].dtype for c in ("displacement", "stress", "damage")) if "step" in sg else None
            return cols, dtypes, have_h, have_s, "step" in sg, sdt

        cols, dtypes, have_h, have_s, has_snaps, self._snap_dtypes = _reading(self.path, False, check, retry=False)[0]
        keep_h = have_h if keep_history is None else int(keep_history)
        if not 0 <= keep_h <= have_h:
            raise RunFileError(f"{self.path}: asked to keep {keep_h} history rows, it has {have_h}")
        keep_s = have_s if keep_snapshots is None else int(keep_snapshots)
        if not 0 <= keep_s <= have_s:
            raise RunFileError(f"{self.path}: asked to keep {keep_s} snapshots, it has {have_s}")
        with self._session(RESERVE_MARGIN + _json_size(attrs) + 64 * 1024, "reopening the run file to append") as f:
            if cols is not None:
                hg = f["history"]
                for c in cols + [HISTORY_MARKER]:
                    hg[c].resize((keep_h,))
            if has_snaps:
                sg = f["snapshots"]
                for c in SNAPSHOT_FIELDS:
                    sg[c].resize(keep_s, axis=0)
            _set_attrs(f.attrs, dict(attrs or {}, complete=0))
            self._root = _decode_attrs(f.attrs)
            _label(f, self._root)  # (a file of an earlier version has none)
            try:  # the frames of the snapshots cut off no longer show a snapshot
                _xdmf.drop_frames(f, keep_s)
            except (OSError, RuntimeError, KeyError):
                pass  # a damaged view: rebuilt or given up in _start_xdmf
        if cols is not None:
            self._history_cols, self._history_dtypes, self._history_in_file = cols, dtypes, True
        self.n_history, self.n_snapshots = keep_h, keep_s

    def _start_xdmf(self, path_x, rebuild):
        """The XDMF view: run.xdmf listing the frames (rebuild: of the kept snapshots, made where missing)."""
        _xdmf.remove_side_files(path_x)
        self.xdmf = XdmfSeries(path_x, self.path, (self.n_nodes, self.n_triangles))
        if rebuild and self.n_snapshots:
            counts, dtypes, self._break_time = _fill_view(self.path, self.mesh, self.plane, self.n_snapshots,
                                                          self._session, self._blocks)
            self.xdmf.dtypes = dtypes
            steps, times = _reading(self.path, False, lambda f: (_get(f["snapshots/step"], slice(0, self.n_snapshots)),
                                                                 _get(f["snapshots/time"], slice(0, self.n_snapshots))),
                                    retry=False)[0]
            for i in range(self.n_snapshots):
                self.xdmf.add(i, float(times[i]), int(steps[i]), counts[i], write=False)
        self.xdmf.write()  # also before the first snapshot: no stale listing of an earlier run

    # --- lock ---------------------------------------------------------------------------
    def _release_lock(self):
        if self._lock_fd is not None:
            release_lock(self.path, self._lock_fd)
            self._lock_fd = None

    # --- one append ---------------------------------------------------------------------
    @contextmanager
    def _session(self, reserve, what):
        """The file open for one append (h5safe.WriteSession); a failure stops the writer."""
        if self._failed is not None:
            raise RunFileError(f"{self.path}: not written since an earlier write failed ({self._failed})")
        try:
            with WriteSession(self.path, reserve, what) as f:
                self.f = f
                yield f
        except RunFileError as err:
            self._failed = err
            raise

    # --- datasets -----------------------------------------------------------------------
    def _resizable(self, group, name, shape_tail, dtype, chunk_len):
        fill = -1 if np.issubdtype(dtype, np.integer) else np.nan
        # an empty axis (no joints) must be extendible: HDF5 chunks have at least one element per axis
        return group.create_dataset(name, shape=(0,) + tuple(shape_tail),
                                    maxshape=(None,) + tuple(s if s > 0 else None for s in shape_tail),
                                    chunks=(chunk_len,) + tuple(max(s, 1) for s in shape_tail), dtype=dtype,
                                    fillvalue=fill, fletcher32=True)

    def _set_history_columns(self, row):
        cols, dtypes = [], []
        for k, v in row.items():
            if k == HISTORY_MARKER:
                raise ValueError(f"history column name {k!r} is reserved")
            if isinstance(v, (bool, np.bool_, int, np.integer)):
                dtypes.append(np.dtype(np.int64))
            elif isinstance(v, (float, np.floating)):
                dtypes.append(np.dtype(np.float64))
            else:
                raise ValueError(f"history column {k!r}: {type(v).__name__} is not a scalar number")
            cols.append(k)
        self._history_cols, self._history_dtypes = cols, dtypes

    def _create_history(self, g):
        for k, dt in zip(self._history_cols, self._history_dtypes):
            self._resizable(g, k, (), dt, self.chunk_rows)
        self._resizable(g, HISTORY_MARKER, (), np.int64, self.chunk_rows)
        g.attrs["columns"] = json.dumps(self._history_cols)
        _label(g.file, self._root)

    def _create_snapshots(self, g, u, stress, damage, mode_ratio):
        n, m, nj = self.n_nodes, self.n_triangles, self.n_joints
        self._resizable(g, "displacement", (n, 2), _float_dtype(u), 1)
        self._resizable(g, "stress", (m, 3), _float_dtype(stress), 1)
        self._resizable(g, "damage", (nj,), _float_dtype(damage), 1)
        self._resizable(g, "joint_state", (nj,), np.int8, 1)
        self._resizable(g, "mode_ratio", (nj,), _float_dtype(mode_ratio), 1)
        self._resizable(g, "time", (), np.float64, self.chunk_rows)
        self._resizable(g, "step", (), np.int64, self.chunk_rows)
        _label(g.file, self._root)

    # --- appends ------------------------------------------------------------------------
    def append_history(self, row: dict):
        """Append one row of scalar columns (the first row fixes the columns).

        Rows reach the file (flushed) in batches: at once with flush_seconds = 0, else once
        flush_seconds have passed since the last batch, and always at flush_history() and
        close(). Writing ~25 resizable columns costs milliseconds; a run writing a row every
        few chunks spent a third of its time there.
        """
        self._check_open()
        if self._history_cols is None:
            self._set_history_columns(row)
        cols = self._history_cols
        if set(row) != set(cols):
            missing, extra = sorted(set(cols) - set(row)), sorted(set(row) - set(cols))
            raise ValueError(f"history row columns differ from the first row's: missing {missing}, extra {extra}")
        self._pending.append([row[k] for k in cols])
        self.n_history += 1
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush_history()

    def flush_history(self):
        """Write the pending history rows (one append: open, write, flush, close)."""
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        cols, rows = self._history_cols, self._pending
        n = self.n_history
        i0 = n - len(rows)
        arrays = [np.array([r[j] for r in rows], dtype=dt) for j, dt in enumerate(self._history_dtypes)]
        c = len(cols) + 1
        # the rows, the chunks they start or move, the chunk indexes' growth, new datasets' headers
        reserve = RESERVE_MARGIN + 8 * c * (len(rows) + 2 * self.chunk_rows) + 40 * c * (n // self.chunk_rows + 1) \
            + (0 if self._history_in_file else 1024 * c)
        with self._session(reserve, "history append") as f:
            g = f["history"]
            if not self._history_in_file:
                self._create_history(g)
            f.swmr_mode = True
            for k, a in zip(cols, arrays):
                d = g[k]
                d.resize((n,))
                d[i0:n] = a
            for k in cols:
                g[k].flush()
            d = g[HISTORY_MARKER]
            d.resize((n,))
            d[i0:n] = np.arange(i0, n)
        self._history_in_file = True
        self._pending = []

    def write_snapshot(self, step, time, u, stress, damage, joint_state, mode_ratio):
        """Append one snapshot (arrays may be numpy or Warp; padding beyond the model's sizes
        is cut); then the XDMF view is updated. Returns the snapshot index."""
        self._check_open()
        n, m, nj = self.n_nodes, self.n_triangles, self.n_joints
        u = _numpy(u)[:n].reshape(n, 2)
        stress = _numpy(stress)[:m].reshape(m, 3)
        damage = _numpy(damage)[:nj]
        damage = joint_damage(damage, nj)
        joint_state = _numpy(joint_state)[:nj].reshape(nj)
        mode_ratio = _numpy(mode_ratio)[:nj].reshape(nj)
        i = self.n_snapshots
        values = dict(displacement=u, stress=stress, damage=damage, joint_state=joint_state.astype(np.int8),
                      mode_ratio=mode_ratio, time=float(time), step=int(step))
        if self._snap_dtypes is None:
            self._snap_dtypes = (_float_dtype(u), _float_dtype(stress), _float_dtype(damage))
        raw = sum(np.asarray(v).nbytes for v in values.values())
        # the data, chunk padding, the time/step chunks, the chunk indexes' growth, new datasets' headers
        reserve = RESERVE_MARGIN + raw + raw // 8 + 32 * self.chunk_rows + 200 * (i + 1) + 8192
        view = block = None
        if self._view:  # this snapshot's frame of the XDMF view (warpfdem.xdmf), and its block if new
            dtypes = _xdmf.frame_dtypes(*self._snap_dtypes)
            break_time = _xdmf.update_break_time(self._break_time, joint_state, time)
            view = _xdmf.frame_arrays(self.mesh, values, self.plane, break_time, dtypes)
            block = _xdmf.block_of(i)
            reserve += _view_reserve(view, None if block in self._blocks else block)
        with self._session(reserve, "snapshot append") as f:
            g = f["snapshots"]
            if "step" not in g:
                self._create_snapshots(g, u, stress, damage, mode_ratio)
            if view is not None:  # before SWMR, which cannot create objects (see warpfdem.xdmf)
                if _xdmf.GROUP not in f:
                    _xdmf.create_view_group(f, _set_attrs)
                if block not in self._blocks:
                    _xdmf.create_block(f, block)
                _xdmf.write_frame(f, i, (n, m, nj), dtypes, view)
            f.swmr_mode = True
            for k in SNAPSHOT_FIELDS[:-1]:
                d = g[k]
                d.resize(i + 1, axis=0)
                d[i] = values[k]
            for k in SNAPSHOT_FIELDS[:-1]:  # on disk before the commit marker
                g[k].flush()
            d = g["step"]
            d.resize((i + 1,))
            d[i] = int(step)
        self.n_snapshots = i + 1
        if view is not None:
            self._blocks.add(block)
            self._break_time = break_time
        if self.xdmf is not None:
            try:
                if self.xdmf.dtypes is None:
                    self.xdmf.dtypes = dtypes
                self.xdmf.add(i, float(time), int(step), len(view["crack_joint"]))
            except RunFileError as err:
                self._failed = err
                raise
        return i

    def write_state(self, state, stress):
        """Snapshot of a warpfdem State with its triangles' stress (e.g. Solver.triangle_fields(state)[0]):
        the writer takes arrays, never a Solver."""
        return self.write_snapshot(state.step, state.time, state.u, stress, state.damage, state.joint_state,
                                   state.mode_ratio)

    # --- closing ------------------------------------------------------------------------
    def _check_open(self):
        if self._closed:
            raise RunFileError(f"{self.path} is closed")

    def close(self, attrs: dict | None = None, complete: bool = True, tables: dict | None = None):
        """Write the pending history rows; then store `attrs` (e.g. the run's summary), `tables`
        ({group: {column: 1-D array}}, e.g. the crack events; a group of that name is replaced)
        and complete = 1, and release the lock. After a failed write it only releases the lock."""
        if self._closed:
            return
        try:
            if self._failed is None:
                self.flush_history()
                tables = {name: {c: np.asarray(v) for c, v in cols.items()} for name, cols in (tables or {}).items()}
                reserve = RESERVE_MARGIN + _json_size(attrs) + sum(
                    v.nbytes + 4096 for cols in tables.values() for v in cols.values())
                with self._session(reserve, "closing the run file") as f:
                    _set_attrs(f.attrs, attrs or {})
                    root = _decode_attrs(f.attrs)
                    for name, cols in tables.items():
                        if name in f:
                            del f[name]
                        g = f.create_group(name)
                        units = _table_units(root, name) or {}
                        if units:
                            _set_attrs(g.attrs, dict(units=units))
                        for col, values in cols.items():
                            d = _checksummed(g, col, values)
                            if col in units:
                                _set_attrs(d.attrs, dict(units=str(units[col])))
                    f.attrs["complete"] = int(bool(complete))
        finally:
            self._closed = True
            self._pending = []
            self._release_lock()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(complete=exc_type is None)
        return False

    def __del__(self):  # pragma: no cover - best effort
        try:
            if not self._closed:
                self._closed = True
                self._release_lock()
        except Exception:
            pass


def _view_reserve(arrays: dict, new_block) -> int:
    """Bytes an append writing a frame of the XDMF view (and filling block new_block, unless None) may take."""
    start, stop = _xdmf.block_range(new_block) if new_block is not None else (0, 0)
    raw = sum(v.nbytes for v in arrays.values())
    return raw + raw // 8 + _xdmf.FRAME_BYTES + _xdmf.GROUP_BYTES * (stop - start)


def _fill_view(path, mesh, plane, k, session, blocks: set):
    """Make the XDMF view's frames of snapshots 0..k-1 that are not in run.h5 (a run written
    without the view, or an earlier version's file), one append each; `session(reserve, what)`
    opens the file for one (the caller holds the writer lock). Updates `blocks` (the frame
    blocks in the file). Returns (crack cells per frame, frame dtypes, break times (nj,))."""
    m = len(mesh["triangles"])
    dims = (len(mesh["points"]), m, len(mesh["joint_nodes"]))
    ok, counts = _reading(path, False, lambda f: _xdmf.frames_in_file(f, k), retry=False)[0]
    blocks.update(j for j, there in enumerate(ok) if there)

    def read_joints(f):
        sg = f["snapshots"]
        return (_get(sg["joint_state"], slice(0, k)), _get(sg["time"], slice(0, k)),
                tuple(sg[c].dtype for c in ("displacement", "stress", "damage")))

    js, times, sdt = _reading(path, False, read_joints, retry=False)[0]
    frame_dtypes = _xdmf.frame_dtypes(*sdt)
    for i in [i for i, c in enumerate(counts) if c is None]:
        snap = _reading(path, False, lambda f: {c: _get(f["snapshots"][c], i) for c in ("stress", "damage",
                                                                                   "joint_state")}, retry=False)[0]
        arrays = _xdmf.frame_arrays(mesh, snap, plane, _xdmf.break_times(js[:i + 1], times[:i + 1]), frame_dtypes)
        j = _xdmf.block_of(i)
        with session(RESERVE_MARGIN + _view_reserve(arrays, None if j in blocks else j),
                     "writing the XDMF view's frames") as f:
            if _xdmf.GROUP not in f:
                _xdmf.create_view_group(f, _set_attrs)
            if j not in blocks:
                _xdmf.create_block(f, j)
            _xdmf.write_frame(f, i, dims, frame_dtypes, arrays)
        blocks.add(j)
        counts[i] = len(arrays["crack_joint"])
    return counts, frame_dtypes, _xdmf.break_times(js, times)


# ------------------------------------------------------------------------------ reader
class _DatasetError(Exception):
    """A dataset's data could not be read (raised as RunFileError naming it, see _read_error)."""

    def __init__(self, name, err):
        super().__init__(name)
        self.name, self.err = name, err


def _get(ds, sel=()):
    """ds[sel], a failed read (a checksum mismatch, ...) raised as _DatasetError naming the dataset."""
    try:
        return ds[sel]
    except (OSError, RuntimeError) as err:
        raise _DatasetError(ds.name, err) from None


def _read_error(path, err) -> RunFileError:
    if isinstance(err, RunFileError):
        return err
    if isinstance(err, _DatasetError):
        why = _reason(err.err)
        if "filter returned failure" in why or "checksum" in why.lower():
            return RunFileError(f"{path}: dataset {err.name} is corrupt: its data does not match its checksum "
                                "(bytes changed on disk or in a copy)")
        return RunFileError(f"{path}: dataset {err.name} cannot be read: {why}")
    why = _reason(err)
    if isinstance(err, KeyError):
        return RunFileError(f"{path}: not a complete warpfdem run file ({why})")
    if "checksum" in why.lower():
        return RunFileError(f"{path}: corrupt HDF5 metadata (checksum mismatch): {why}")
    return RunFileError(f"{path}: cannot be read: {why}")


def _open_for_read(path, recover_dead: bool):
    """(h5py.File, swmr) for reading a finished, live or killed run."""
    try:
        return h5py.File(path, "r"), False
    except OSError as err:
        if "already open for" not in str(err):
            raise
    flags = status_flags(path)
    alive = writer_alive(path)
    if recover_dead and alive is False:
        try:
            recover(path)
            return h5py.File(path, "r"), False
        except OSError:
            pass  # e.g. a read-only file: read it as it is if we can
    if flags & FLAG_SWMR_WRITE:
        return h5py.File(path, "r", swmr=True), True
    raise RunFileError(f"{path}: written by a writer that is {'still running' if alive else 'gone'} "
                       "and not in SWMR mode; recover(path) clears the write mark of a dead writer's file")


def _alive(path) -> bool:
    try:
        return writer_alive(path) is True
    except OSError:
        return False


def _reading(path, recover_dead: bool, fn, retry: bool = True):
    """(fn(open file), swmr). A live writer may be inside an append (its file open for writing, or a
    chunk being rewritten under the reader): retried for up to READ_RETRY_SECONDS (retry=False: the
    writer itself reads). Failures are RunFileError (naming the dataset where one could not be
    read); a missing file FileNotFoundError."""
    deadline = time.monotonic() + READ_RETRY_SECONDS
    while True:
        try:
            f, swmr = _open_for_read(path, recover_dead)
            with f:
                return fn(f), swmr
        except FileNotFoundError:
            raise
        except (OSError, RuntimeError, KeyError, _DatasetError) as err:
            if retry and time.monotonic() < deadline and _alive(path):
                time.sleep(0.02)
                continue
            raise _read_error(path, err) from None


@dataclass
class Run:
    """What read_run returns: mesh and history in memory, snapshots read on demand."""

    path: str
    attrs: dict
    mesh: dict
    history: dict
    times: np.ndarray
    steps: np.ndarray
    plane: str = "strain"
    complete: bool = False
    swmr: bool = False
    recover_dead: bool = True
    history_units: dict = field(default_factory=dict)  # {column: unit} from the history datasets' attributes
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_snapshots(self) -> int:
        return len(self.steps)

    def __len__(self):
        return self.n_snapshots

    def frame_index(self, frame: int) -> int:
        k = self.n_snapshots
        if k == 0:
            raise IndexError(f"{self.path} has no snapshots")
        i = frame + k if frame < 0 else frame
        if not 0 <= i < k:
            raise IndexError(f"frame {frame} out of range: {self.path} has {k} snapshots")
        return i

    def snapshot(self, frame: int = -1) -> dict:
        """One snapshot: time, step, displacement (n, 2), stress (m, 3), damage, joint_state, mode_ratio."""
        i = self.frame_index(frame)
        if i in self._cache:
            return self._cache[i]

        def read(f):
            g = f["snapshots"]
            return {k: _get(g[k], i) for k in SNAPSHOT_FIELDS}

        out = _reading(self.path, self.recover_dead, read)[0]
        out["time"] = float(out["time"])
        out["step"] = int(out["step"])
        out["index"] = i
        if len(self._cache) > 8:
            self._cache.clear()
        self._cache[i] = out
        return out

    def cell_fields(self, frame: int = -1) -> dict:
        """Per-triangle stress_xx/yy/xy, von_mises [Pa], max_damage, broken_edges of a snapshot."""
        return cell_fields(self.mesh, self.snapshot(frame), self.plane)

    def history_frame(self):
        """The history as a pandas DataFrame (a column per history column, in order), with
        df.attrs["units"] = {column: unit} ("" dimensionless; from the root attribute
        history_units when present, else the datasets' units attributes; columns without a
        stated unit are left out) and df.attrs["sign_convention"] where the run states one."""
        import pandas as pd

        df = pd.DataFrame({c: np.asarray(v) for c, v in self.history.items()})
        units = self.attrs.get("history_units")
        units = units if isinstance(units, dict) else self.history_units
        df.attrs["units"] = {c: str(units[c]) for c in df.columns if c in units}
        sign = self.attrs.get("history_sign_convention", self.attrs.get("sign_convention"))
        if isinstance(sign, str):
            df.attrs["sign_convention"] = sign
        return df

    def series(self, name: str) -> np.ndarray:
        """A whole snapshot dataset (k, ...) (e.g. "joint_state"), the complete snapshots only."""
        k = self.n_snapshots
        return _reading(self.path, self.recover_dead, lambda f: _get(f["snapshots"][name], slice(0, k)))[0]


def read_run(path, recover: bool = True) -> Run:
    """Read a run.h5: finished, being written, or killed.

    A killed run's "open for writing" mark is cleared (see `recover`) when its writer is
    certainly dead and recover=True, so other tools open the file afterwards too; only
    complete snapshots and history rows (those whose commit marker was written) count.
    Mesh and history are read (and checksum-verified) here, a snapshot when asked for:
    a corrupt dataset raises RunFileError naming the file and the dataset.
    """
    path = os.fspath(path)

    def read(f):
        attrs = _decode_attrs(f.attrs)
        if attrs.get("format") != FORMAT:
            raise RunFileError(f"{path} is not a warpfdem run file (format {attrs.get('format')!r})")
        mesh = {k: _get(f["mesh"][k]) for k in f["mesh"]}
        history, units = {}, {}
        hg = f["history"]
        if HISTORY_MARKER in hg:
            cols = json.loads(hg.attrs["columns"])
            k = _complete_rows(_get(hg[HISTORY_MARKER]), [len(hg[c]) for c in cols])
            history = {c: _get(hg[c], slice(0, k)) for c in cols}
            for c in cols:
                if "units" in hg[c].attrs:
                    u = hg[c].attrs["units"]
                    units[c] = u.decode() if isinstance(u, bytes) else str(u)
        sg = f["snapshots"]
        if "step" in sg:
            steps = _get(sg["step"])
            k = _complete_rows(steps, [len(sg[c]) for c in SNAPSHOT_FIELDS])
            steps, times = steps[:k], _get(sg["time"], slice(0, k))
        else:
            steps, times = np.zeros(0, np.int64), np.zeros(0)
        return attrs, mesh, history, steps, times, units

    (attrs, mesh, history, steps, times, units), swmr = _reading(path, recover, read)
    return Run(path=path, attrs=attrs, mesh=mesh, history=history, times=times, steps=steps,
               plane=attrs.get("plane", "strain"), complete=bool(attrs.get("complete", 0)), swmr=swmr,
               recover_dead=recover, history_units=units)


# ------------------------------------------------------------------------------ XDMF
def write_xdmf(path_h5, path_xdmf=None) -> str | None:
    """Write the XDMF view of a run.h5 (`<stem>.xdmf` beside it unless path_xdmf), e.g. of a
    finished or killed run, or of one written with xdmf=False or by an earlier version.

    The frames missing from run.h5 are added to it first (taking the writer lock: refused
    while a writer runs). Returns the XDMF path, or None when the run has no snapshot yet.
    A failure is a RunFileError naming the XDMF file first.
    """
    path_h5 = os.fspath(path_h5)
    path_xdmf = os.path.splitext(path_h5)[0] + ".xdmf" if path_xdmf is None else os.fspath(path_xdmf)
    run = read_run(path_h5)
    k = run.n_snapshots
    if k == 0:
        return None
    mesh = mesh_arrays(dict(run.mesh, plane=run.plane))[0]
    try:
        m = len(mesh["triangles"])
        counts = _reading(path_h5, True, lambda f: _xdmf.frames_in_file(f, k))[0][1]
        if any(c is None for c in counts):
            fd = take_lock(path_h5)
            try:
                counts, dtypes, _ = _fill_view(path_h5, mesh, run.plane, k,
                                               lambda reserve, what: WriteSession(path_h5, reserve, what), set())
            finally:
                release_lock(path_h5, fd)
        else:
            dtypes = _reading(path_h5, True, lambda f: _xdmf.frame_dtypes(
                *(f["snapshots"][c].dtype for c in ("displacement", "stress", "damage"))))[0]
        series = XdmfSeries(path_xdmf, path_h5, (len(mesh["points"]), m), dtypes)
        for i in range(k):
            series.add(i, float(run.times[i]), int(run.steps[i]), counts[i], write=False)
        series.write()
    except RunFileError as err:
        out = RunFileError(f"{path_xdmf}: not written: {err}" if not str(err).startswith(path_xdmf) else str(err))
        out.errno = err.errno
        raise out from None
    return path_xdmf


# ------------------------------------------------------------------------------- CSV
def write_history_csv(path, rows, columns=None) -> str:
    """Write history.csv from a list of row dicts, a dict of columns, a Run or a run.h5 path
    (columns: the header when there may be no rows)."""
    if isinstance(rows, (str, os.PathLike)):
        rows = read_run(rows).history
    elif isinstance(rows, Run):
        rows = rows.history
    if isinstance(rows, dict):
        cols = list(rows)
        n = min((len(rows[c]) for c in cols), default=0)
        rows = [{c: rows[c][i].item() if hasattr(rows[c][i], "item") else rows[c][i] for c in cols}
                for i in range(n)]
    rows = list(rows)
    cols = list(columns) if columns is not None else (list(rows[0]) if rows else [])
    buf = _io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, buf.getvalue().encode("utf-8"), "writing the table")
    return os.fspath(path)


def read_history_csv(path) -> dict:
    """history.csv -> dict of numpy arrays (int columns stay int)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    out = {}
    for c in rows[0]:
        vals = [r[c] for r in rows]
        try:
            out[c] = np.array([int(v) for v in vals], np.int64)
        except ValueError:
            out[c] = np.array([float(v) for v in vals])
    return out
