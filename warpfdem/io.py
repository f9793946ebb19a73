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
                      displacement (k, n, 2) [m], stress (k, m, 3) xx, yy, xy [Pa],
                      damage (k, nj) (largest of the 3 integration points), joint_state (k, nj)
                      int8 (0 intact, 1 Mode I, 2 Mode II, 3 mixed), mode_ratio (k, nj);
                      "step" is written last and is the commit marker (fill value -1)

Crash safety. The file is created with libver="latest" and switched to SWMR
(single-writer/multiple-reader) mode as soon as every dataset exists (both groups are
created lazily, from the first history row and the first snapshot, because SWMR forbids
creating objects later; pass `history_columns` to create the history at once). In SWMR
mode HDF5 writes metadata in an order that keeps the file consistent at every instant,
and every append ends with a flush, so a SIGKILL leaves a file holding every snapshot
and history row appended before it. HDF5 then leaves the superblock marked "open for
writing": plain readers (h5py's default, meshio, ParaView) refuse such a file until the
mark is cleared (what `h5clear -s` does). `read_run` handles this: it opens a live run
in SWMR-read mode, and clears the mark of a run whose writer is dead (`recover`). The
writer holds an exclusive lock on `<run.h5>.lock` for its lifetime, which the kernel
releases when the process dies: that is how a dead writer is told from a live one.

XDMF. ParaView's and meshio's XDMF readers differ in what they accept (meshio reads only
whole HDF5 datasets, no hyperslabs), and a killed run.h5 is unreadable for them until
recovered, so the XDMF file refers to small side files in `<stem>_xdmf/`: `mesh.h5`
and one `sNNNNNN.h5` per snapshot with the fields ParaView shows (node vector
"displacement" padded to 3 components for Warp By Vector; cell fields stress_xx,
stress_yy, stress_xy, von_mises [Pa], max_damage, broken_edges, tri_kind). Each side file
and the XDMF file itself are written to a temporary name and renamed, so the XDMF is
valid after a kill at any instant.
"""
from __future__ import annotations

import csv
import datetime as _dt
import errno
import fcntl
import json
import os
import struct
import time
from dataclasses import dataclass, field

import h5py
import numpy as np

FORMAT = "warpfdem-run"
FORMAT_VERSION = 1

#: snapshot datasets in write order ("step", the commit marker, is written last)
SNAPSHOT_FIELDS = ("displacement", "stress", "damage", "joint_state", "mode_ratio", "time", "step")
MESH_FIELDS = ("points", "triangles", "tri_kind", "tri_body", "tri_material", "tri_poisson",
               "joint_nodes", "joint_edges")
HISTORY_MARKER = "_row"

JOINT_INTACT, JOINT_MODE_I, JOINT_MODE_II, JOINT_MIXED = 0, 1, 2, 3


class RunFileError(OSError):
    """run.h5 cannot be opened or written as asked (the message says why)."""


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
        h = model.host
        nu = np.array([mat.poisson_ratio for mat in model.materials] or [0.0])
        mesh = dict(points=h["X"], triangles=h["tri_nodes"], tri_kind=h["tri_kind"], tri_body=h["tri_body"],
                    tri_material=h["tri_material"], tri_poisson=nu[h["tri_material"]],
                    joint_nodes=h["joint_nodes"], joint_edges=h["joint_edges"])
        plane = model.plane
    dtypes = dict(points=np.float64, tri_poisson=np.float64)
    mesh = {k: np.ascontiguousarray(v, dtype=dtypes.get(k, np.int32)) for k, v in mesh.items()}
    mesh["points"] = mesh["points"].reshape(-1, 2)
    mesh["triangles"] = mesh["triangles"].reshape(-1, 3)
    mesh["joint_nodes"] = mesh["joint_nodes"].reshape(-1, 4)
    mesh["joint_edges"] = mesh["joint_edges"].reshape(-1, 4)
    return mesh, plane


# --------------------------------------------------------------------- derived fields
def von_mises(stress, poisson=None, plane="strain") -> np.ndarray:
    """Von Mises stress [Pa] of in-plane stresses (m, 3) = xx, yy, xy.

    Plane strain: sigma_zz = nu (sigma_xx + sigma_yy) with the triangle's Poisson's ratio
    (`poisson`, scalar or (m,)); plane stress: sigma_zz = 0.
    """
    s = np.asarray(stress, dtype=np.float64).reshape(-1, 3)
    sxx, syy, sxy = s[:, 0], s[:, 1], s[:, 2]
    szz = np.zeros_like(sxx) if plane == "stress" or poisson is None else np.asarray(poisson) * (sxx + syy)
    return np.sqrt(0.5 * ((sxx - syy) ** 2 + (syy - szz) ** 2 + (szz - sxx) ** 2) + 3.0 * sxy ** 2)


def joint_fields_per_triangle(mesh, damage, joint_state):
    """(max_damage (m,), broken_edges (m,) int32): per triangle, over the joints on its edges."""
    m = len(mesh["triangles"])
    je = mesh["joint_edges"]
    dmax = np.zeros(m)
    broken = np.zeros(m, np.int32)
    if len(je):
        d = np.asarray(damage, dtype=np.float64).reshape(len(je), -1).max(1)
        b = (np.asarray(joint_state).reshape(-1) > 0).astype(np.int32)
        for col in (0, 2):
            np.maximum.at(dmax, je[:, col], d)
            np.add.at(broken, je[:, col], b)
    return dmax, broken


def cell_fields(mesh, snap, plane="strain") -> dict:
    """Per-triangle fields of one snapshot: stress_xx/yy/xy, von_mises [Pa], max_damage, broken_edges."""
    s = np.asarray(snap["stress"], dtype=np.float64)
    dmax, broken = joint_fields_per_triangle(mesh, snap["damage"], snap["joint_state"])
    return dict(stress_xx=s[:, 0], stress_yy=s[:, 1], stress_xy=s[:, 2],
                von_mises=von_mises(s, mesh.get("tri_poisson"), plane), max_damage=dmax, broken_edges=broken)


# ----------------------------------------------------------------- superblock status
_M32 = 0xFFFFFFFF
_SUPER_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_FLAG_WRITE = 0x01
_FLAG_SWMR_WRITE = 0x04


def _rot(x, k):
    return ((x << k) | (x >> (32 - k))) & _M32


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle, the checksum HDF5 puts on v2/v3 superblocks."""
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & _M32
    i = 0
    w = lambda j: int.from_bytes(data[j:j + 4], "little")  # noqa: E731
    while n > 12:
        a, b, c = (a + w(i)) & _M32, (b + w(i + 4)) & _M32, (c + w(i + 8)) & _M32
        a = (a - c) & _M32; a ^= _rot(c, 4); c = (c + b) & _M32  # noqa: E702
        b = (b - a) & _M32; b ^= _rot(a, 6); a = (a + c) & _M32  # noqa: E702
        c = (c - b) & _M32; c ^= _rot(b, 8); b = (b + a) & _M32  # noqa: E702
        a = (a - c) & _M32; a ^= _rot(c, 16); c = (c + b) & _M32  # noqa: E702
        b = (b - a) & _M32; b ^= _rot(a, 19); a = (a + c) & _M32  # noqa: E702
        c = (c - b) & _M32; c ^= _rot(b, 4); b = (b + a) & _M32  # noqa: E702
        n -= 12
        i += 12
    if n == 0:
        return c
    tail = data[i:i + n] + bytes(12 - n)
    a, b, c = (a + int.from_bytes(tail[0:4], "little")) & _M32, \
        (b + int.from_bytes(tail[4:8], "little")) & _M32, (c + int.from_bytes(tail[8:12], "little")) & _M32
    c ^= b; c = (c - _rot(b, 14)) & _M32  # noqa: E702
    a ^= c; a = (a - _rot(c, 11)) & _M32  # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & _M32  # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & _M32  # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & _M32  # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & _M32  # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & _M32  # noqa: E702
    return c


def _superblock(path):
    """(offset, raw bytes, version, size_of_offsets) of the v2/v3 superblock, or None."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        base = 0
        while base + 64 <= size:
            f.seek(base)
            head = f.read(64)
            if head[:8] == _SUPER_SIGNATURE:
                version, so = head[8], head[9]
                if version < 2:
                    return base, head, version, so
                n = 12 + 4 * so + 4
                f.seek(base)
                return base, f.read(n), version, so
            base = 512 if base == 0 else 2 * base
    return None


def status_flags(path) -> int:
    """The file-consistency flags of an HDF5 file (0 = closed cleanly or old format)."""
    sb = _superblock(path)
    if sb is None or sb[2] < 3:
        return 0
    return sb[1][11]


def _lock_path(path_h5):
    return os.fspath(path_h5) + ".lock"


def writer_alive(path_h5) -> bool | None:
    """True if a RunWriter process holds the file, False if its writer is gone, None if unknown."""
    lock = _lock_path(path_h5)
    if os.path.exists(lock):
        return _locked(lock)
    if status_flags(path_h5) & _FLAG_SWMR_WRITE:
        return None  # a SWMR writer gives up HDF5's own lock: nothing to tell by
    return _locked(path_h5)  # HDF5 holds a flock() on files it has open for writing


def _locked(path) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return True
        raise
    finally:
        os.close(fd)  # closing releases a lock we took
    return False


def recover(path_h5, force: bool = False) -> bool:
    """Clear the "open for writing" mark a killed writer left on run.h5 (like `h5clear -s`).

    Also raises the superblock's end-of-allocation address to the file size, so data
    written after the last superblock flush is addressable. Refuses while the writer is
    alive (or cannot be told dead) unless force=True. Returns True if the file changed.
    """
    sb = _superblock(path_h5)
    if sb is None:
        raise RunFileError(f"{path_h5}: not an HDF5 file")
    base, raw, version, so = sb
    if version < 3 or raw[11] == 0:
        return False
    if not force and writer_alive(path_h5) is not False:
        raise RunFileError(f"{path_h5}: its writer may still be running; not clearing the write mark "
                           "(pass force=True if you know it is dead)")
    stored = struct.unpack("<I", raw[-4:])[0]
    if _lookup3(raw[:-4]) != stored:
        raise RunFileError(f"{path_h5}: superblock checksum mismatch; not touching the file")
    fmt = {4: "<I", 8: "<Q"}[so]
    eoa_at = 12 + 2 * so
    eoa = struct.unpack(fmt, raw[eoa_at:eoa_at + so])[0]
    eof = os.path.getsize(path_h5) - base
    new = bytearray(raw)
    new[11] = 0
    new[eoa_at:eoa_at + so] = struct.pack(fmt, max(eoa, eof))
    new[-4:] = struct.pack("<I", _lookup3(bytes(new[:-4])))
    with open(path_h5, "r+b") as f:
        f.seek(base)
        f.write(new)
        f.flush()
        os.fsync(f.fileno())
    return True


def _complete_rows(marker, lengths) -> int:
    """Rows whose commit marker was written (marker >= 0) and every column holds."""
    k = min([len(marker)] + list(lengths))
    bad = np.nonzero(np.asarray(marker)[:k] < 0)[0]
    return int(bad[0]) if len(bad) else int(k)


# ------------------------------------------------------------------------------ writer
class RunWriter:
    """Writes run.h5 incrementally (see the module docstring); one writer per file.

    path_h5: the HDF5 file (overwritten); model: a warpfdem Model (or a dict of the /mesh
    arrays, with "plane"); attrs: root attributes (dicts and lists are JSON-encoded);
    history_columns: the history's column names, to create it (and enter SWMR mode) at
    once; xdmf: True = `<stem>.xdmf` beside the file, a path, or False for none.

    append=True reopens an existing run.h5 of the same mesh instead (a resumed run, e.g.
    after a kill): the dead writer's write mark is cleared, the history is cut back to its
    first `keep_history` rows and the snapshots to the first `keep_snapshots` (None = every
    complete one), `attrs` are merged into the root attributes, complete is reset to 0,
    and the XDMF view is rebuilt from the kept snapshots; appends then continue.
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
        self._lock_fd = None
        self._take_lock()
        if append:
            try:
                self._reopen(attrs, keep_history, keep_snapshots, xdmf)
            except Exception:
                if getattr(self, "f", None) is not None:
                    self.f.close()
                self._closed = True
                self._release_lock()
                raise
            return
        try:
            self.f = h5py.File(self.path, "w", libver="latest")
        except Exception:
            self._release_lock()
            raise
        self.swmr = False
        self.n_snapshots = 0
        self.n_history = 0
        self._history_cols = None
        self._closed = False
        f = self.f
        root = dict(format=FORMAT, format_version=FORMAT_VERSION, plane=self.plane, complete=0,
                    created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        try:
            from . import __version__
            root["warpfdem_version"] = __version__
        except ImportError:  # pragma: no cover
            pass
        root.update(attrs or {})
        _set_attrs(f.attrs, root)
        g = f.create_group("mesh")
        for k, v in self.mesh.items():
            g.create_dataset(k, data=v)
        f.create_group("history")
        f.create_group("snapshots")
        if history_columns is not None:
            self._create_history({c: 0.0 for c in history_columns})
        f.flush()
        self.xdmf = None
        if xdmf:
            path_x = os.path.splitext(self.path)[0] + ".xdmf" if xdmf is True else os.fspath(xdmf)
            self.xdmf = XdmfSeries(path_x, self.mesh)

    def _reopen(self, attrs, keep_history, keep_snapshots, xdmf):
        """append=True: reopen, cut back and continue an existing run file (see the class docstring)."""
        self.f = None
        if not os.path.isfile(self.path):
            raise RunFileError(f"{self.path}: no run file to append to")
        recover(self.path, force=True)  # we hold the writer lock: any earlier writer is gone
        self.f = f = h5py.File(self.path, "r+", libver="latest")
        self.swmr = False
        self._closed = False
        self._history_cols = None
        if _decode_attrs(f.attrs).get("format") != FORMAT:
            raise RunFileError(f"{self.path} is not a warpfdem run file")
        for k, v in self.mesh.items():
            if k not in f["mesh"] or not np.array_equal(f["mesh"][k][()], v):
                raise RunFileError(f"{self.path}: its mesh ({k}) differs from the model's; not appending")
        hg, sg = f["history"], f["snapshots"]
        have = _complete_rows(hg[HISTORY_MARKER][()], [len(hg[c]) for c in json.loads(hg.attrs["columns"])]) \
            if HISTORY_MARKER in hg else 0
        keep = have if keep_history is None else int(keep_history)
        if not 0 <= keep <= have:
            raise RunFileError(f"{self.path}: asked to keep {keep} history rows, it has {have}")
        if HISTORY_MARKER in hg:
            self._history_cols = json.loads(hg.attrs["columns"])
            for c in self._history_cols + [HISTORY_MARKER]:
                hg[c].resize((keep,))
        self.n_history = keep
        have = _complete_rows(sg["step"][()], [len(sg[c]) for c in SNAPSHOT_FIELDS]) if "step" in sg else 0
        keep = have if keep_snapshots is None else int(keep_snapshots)
        if not 0 <= keep <= have:
            raise RunFileError(f"{self.path}: asked to keep {keep} snapshots, it has {have}")
        if "step" in sg:
            for c in SNAPSHOT_FIELDS:
                sg[c].resize(keep, axis=0)
        self.n_snapshots = keep
        _set_attrs(f.attrs, dict(attrs or {}, complete=0))
        f.flush()
        self._maybe_start_swmr()
        self.xdmf = None
        if xdmf:
            path_x = os.path.splitext(self.path)[0] + ".xdmf" if xdmf is True else os.fspath(xdmf)
            self.xdmf = XdmfSeries(path_x, self.mesh)
            for i in range(self.n_snapshots):
                snap = {k: sg[k][i] for k in SNAPSHOT_FIELDS}
                self.xdmf.add(i, float(snap["time"]), int(snap["step"]), snap["displacement"],
                              cell_fields(self.mesh, snap, self.plane), write_xml=False)
            self.xdmf.write()

    # --- lock ---------------------------------------------------------------------------
    def _take_lock(self):
        fd = os.open(_lock_path(self.path), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunFileError(f"{self.path} is being written by another process")
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def _release_lock(self):
        if self._lock_fd is not None:
            try:
                os.unlink(_lock_path(self.path))
            except FileNotFoundError:
                pass
            os.close(self._lock_fd)
            self._lock_fd = None

    # --- datasets -----------------------------------------------------------------------
    def _resizable(self, group, name, shape_tail, dtype, chunk_len):
        fill = -1 if np.issubdtype(dtype, np.integer) else np.nan
        # an empty axis (no joints) must be extendible: HDF5 chunks have at least one element per axis
        return group.create_dataset(name, shape=(0,) + tuple(shape_tail),
                                    maxshape=(None,) + tuple(s if s > 0 else None for s in shape_tail),
                                    chunks=(chunk_len,) + tuple(max(s, 1) for s in shape_tail), dtype=dtype,
                                    fillvalue=fill)

    def _create_history(self, row):
        if self.swmr:
            raise RunFileError("history columns must be known before SWMR mode starts (pass history_columns)")
        g = self.f["history"]
        cols = []
        for k, v in row.items():
            if k == HISTORY_MARKER:
                raise ValueError(f"history column name {k!r} is reserved")
            if isinstance(v, (bool, np.bool_, int, np.integer)):
                dt = np.int64
            elif isinstance(v, (float, np.floating)):
                dt = np.float64
            else:
                raise ValueError(f"history column {k!r}: {type(v).__name__} is not a scalar number")
            self._resizable(g, k, (), dt, self.chunk_rows)
            cols.append(k)
        self._resizable(g, HISTORY_MARKER, (), np.int64, self.chunk_rows)
        g.attrs["columns"] = json.dumps(cols)
        self._history_cols = cols
        self._maybe_start_swmr()

    def _create_snapshots(self, u, stress, damage, mode_ratio):
        g = self.f["snapshots"]
        n, m, nj = self.n_nodes, self.n_triangles, self.n_joints
        self._resizable(g, "displacement", (n, 2), _float_dtype(u), 1)
        self._resizable(g, "stress", (m, 3), _float_dtype(stress), 1)
        self._resizable(g, "damage", (nj,), _float_dtype(damage), 1)
        self._resizable(g, "joint_state", (nj,), np.int8, 1)
        self._resizable(g, "mode_ratio", (nj,), _float_dtype(mode_ratio), 1)
        self._resizable(g, "time", (), np.float64, self.chunk_rows)
        self._resizable(g, "step", (), np.int64, self.chunk_rows)
        self._maybe_start_swmr()

    def _maybe_start_swmr(self):
        if not self.swmr and self._history_cols is not None and "step" in self.f["snapshots"]:
            self.f.flush()
            self.f.swmr_mode = True
            self.swmr = True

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
            self._create_history(row)
        cols = self._history_cols
        if set(row) != set(cols):
            missing, extra = sorted(set(cols) - set(row)), sorted(set(row) - set(cols))
            raise ValueError(f"history row columns differ from the first row's: missing {missing}, extra {extra}")
        self._pending.append([row[k] for k in cols])
        self.n_history += 1
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush_history()

    def flush_history(self):
        """Write the pending history rows and flush the file."""
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        g = self.f["history"]
        n = self.n_history
        i0 = n - len(self._pending)
        for j, k in enumerate(self._history_cols):
            d = g[k]
            d.resize((n,))
            d[i0:n] = np.array([r[j] for r in self._pending], dtype=d.dtype)
        for k in self._history_cols:
            g[k].flush()
        d = g[HISTORY_MARKER]
        d.resize((n,))
        d[i0:n] = np.arange(i0, n)
        d.flush()
        self.f.flush()
        self._pending = []

    def write_snapshot(self, step, time, u, stress, damage, joint_state, mode_ratio):
        """Append one snapshot (arrays may be numpy or Warp; padding beyond the model's sizes
        is cut); flushed, then the XDMF view is updated. Returns the snapshot index."""
        self._check_open()
        n, m, nj = self.n_nodes, self.n_triangles, self.n_joints
        u = _numpy(u)[:n].reshape(n, 2)
        stress = _numpy(stress)[:m].reshape(m, 3)
        damage = _numpy(damage)[:nj]
        damage = damage.reshape(nj, -1).max(1) if nj and damage.ndim > 1 else damage.reshape(nj)
        joint_state = _numpy(joint_state)[:nj].reshape(nj)
        mode_ratio = _numpy(mode_ratio)[:nj].reshape(nj)
        g = self.f["snapshots"]
        if "step" not in g:
            self._create_snapshots(u, stress, damage, mode_ratio)
        i = self.n_snapshots
        values = dict(displacement=u, stress=stress, damage=damage, joint_state=joint_state.astype(np.int8),
                      mode_ratio=mode_ratio, time=float(time), step=int(step))
        for k in SNAPSHOT_FIELDS[:-1]:
            d = g[k]
            d.resize(i + 1, axis=0)
            d[i] = values[k]
        for k in SNAPSHOT_FIELDS[:-1]:
            g[k].flush()
        d = g["step"]
        d.resize((i + 1,))
        d[i] = int(step)
        d.flush()
        self.f.flush()
        self.n_snapshots = i + 1
        if self.xdmf is not None:
            snap = dict(values, damage=damage, joint_state=joint_state)
            self.xdmf.add(i, float(time), int(step), u, cell_fields(self.mesh, snap, self.plane))
        return i

    def write_state(self, state, solver=None, stress=None):
        """Snapshot of a warpfdem State (stress from solver.triangle_fields unless given)."""
        if stress is None:
            if solver is None:
                raise ValueError("write_state needs the solver (for the stress) or the stress array")
            stress = solver.triangle_fields(state)[0]
        return self.write_snapshot(state.step, state.time, state.u, stress, state.damage, state.joint_state,
                                   state.mode_ratio)

    # --- closing ------------------------------------------------------------------------
    def _check_open(self):
        if self._closed:
            raise RunFileError(f"{self.path} is closed")

    def close(self, attrs: dict | None = None, complete: bool = True, tables: dict | None = None):
        """Close the file; then store `attrs` (e.g. the run's summary), `tables` ({group: {column:
        1-D array}}, e.g. the crack events; a group of that name is replaced) and complete = 1."""
        if self._closed:
            return
        try:
            self.flush_history()
        finally:
            self._closed = True
        try:
            self.f.close()
            with h5py.File(self.path, "r+") as f:
                _set_attrs(f.attrs, attrs or {})
                for name, cols in (tables or {}).items():
                    if name in f:
                        del f[name]
                    g = f.create_group(name)
                    for col, values in cols.items():
                        g.create_dataset(col, data=np.asarray(values))
                f.attrs["complete"] = int(bool(complete))
        finally:
            self._release_lock()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(complete=exc_type is None)
        return False

    def __del__(self):  # pragma: no cover - best effort
        try:
            if not self._closed:
                self.f.close()
                self._release_lock()
        except Exception:
            pass


# -------------------------------------------------------------------------------- XDMF
def _xdmf_type(a):
    a = np.asarray(a)
    kind = "Int" if np.issubdtype(a.dtype, np.integer) else "Float"
    return kind, a.dtype.itemsize


def _write_h5_atomic(path, arrays: dict):
    tmp = path + ".tmp"
    with h5py.File(tmp, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    os.replace(tmp, path)


class XdmfSeries:
    """An XDMF 3 temporal collection over side files in `<stem>_xdmf/`, rewritten per snapshot."""

    CELL_FIELDS = ("stress_xx", "stress_yy", "stress_xy", "von_mises", "max_damage", "broken_edges")

    def __init__(self, path_xdmf, mesh: dict):
        self.path = os.fspath(path_xdmf)
        stem = os.path.splitext(os.path.basename(self.path))[0]
        self.rel_dir = f"{stem}_xdmf"
        self.dir = os.path.join(os.path.dirname(os.path.abspath(self.path)), self.rel_dir)
        os.makedirs(self.dir, exist_ok=True)
        for name in os.listdir(self.dir):  # leftovers of an earlier run with this name
            if name.endswith(".h5") or name.endswith(".tmp"):
                os.unlink(os.path.join(self.dir, name))
        self.n_nodes = len(mesh["points"])
        self.n_triangles = len(mesh["triangles"])
        _write_h5_atomic(os.path.join(self.dir, "mesh.h5"),
                         dict(points=mesh["points"], triangles=mesh["triangles"].astype(np.int32),
                              tri_kind=mesh["tri_kind"].astype(np.int32), tri_body=mesh["tri_body"].astype(np.int32),
                              tri_material=mesh["tri_material"].astype(np.int32)))
        self.entries = []  # (time, step, file name, {name: (kind, precision)})
        self._text = {}  # file name -> its <Grid> element

    def add(self, index, time, step, u, fields: dict, write_xml: bool = True):
        """Write snapshot `index`'s side file, then (write_xml) the XDMF file listing it."""
        name = f"s{index:06d}.h5"
        u = np.asarray(u)
        disp = np.zeros((len(u), 3), dtype=u.dtype if u.dtype in (np.float32, np.float64) else np.float64)
        disp[:, :2] = u
        arrays = dict(displacement=disp)
        for k in self.CELL_FIELDS:
            v = np.asarray(fields[k])
            arrays[k] = v.astype(np.int32) if np.issubdtype(v.dtype, np.integer) else v.astype(np.float64)
        _write_h5_atomic(os.path.join(self.dir, name), arrays)
        types = {k: _xdmf_type(v) for k, v in arrays.items()}
        self.entries = [e for e in self.entries if e[2] != name] + [(float(time), int(step), name, types)]
        self._text.pop(name, None)
        if write_xml:
            self.write()

    def _entry(self, time, step, name, types):
        n, m, d = self.n_nodes, self.n_triangles, self.rel_dir

        def item(dims, kind, prec, ref):
            return (f'<DataItem Dimensions="{dims}" NumberType="{kind}" Precision="{prec}" '
                    f'Format="HDF">{d}/{ref}</DataItem>')

        lines = [f'      <Grid Name="step_{step}" GridType="Uniform">',
                 f'        <Time Value="{time!r}"/>',
                 f'        <Topology TopologyType="Triangle" NumberOfElements="{m}">',
                 "          " + item(f"{m} 3", "Int", 4, "mesh.h5:/triangles"),
                 "        </Topology>",
                 '        <Geometry GeometryType="XY">',
                 "          " + item(f"{n} 2", "Float", 8, "mesh.h5:/points"),
                 "        </Geometry>"]
        kind, prec = types["displacement"]
        lines += ['        <Attribute Name="displacement" AttributeType="Vector" Center="Node">',
                  "          " + item(f"{n} 3", kind, prec, f"{name}:/displacement"),
                  "        </Attribute>"]
        for k in self.CELL_FIELDS:
            kind, prec = types[k]
            lines += [f'        <Attribute Name="{k}" AttributeType="Scalar" Center="Cell">',
                      "          " + item(f"{m}", kind, prec, f"{name}:/{k}"),
                      "        </Attribute>"]
        lines += ['        <Attribute Name="tri_kind" AttributeType="Scalar" Center="Cell">',
                  "          " + item(f"{m}", "Int", 4, "mesh.h5:/tri_kind"),
                  "        </Attribute>",
                  "      </Grid>"]
        return "\n".join(lines)

    def write(self):
        """(Re)write the XDMF file listing every snapshot added so far (temporary name + rename)."""
        lines = ['<?xml version="1.0" encoding="utf-8"?>',
                 '<Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">',
                 "  <Domain>",
                 '    <Grid Name="warpfdem" GridType="Collection" CollectionType="Temporal">']
        for e in self.entries:
            if e[2] not in self._text:
                self._text[e[2]] = self._entry(*e)
            lines.append(self._text[e[2]])
        lines += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            f.write("\n".join(lines))
        os.replace(tmp, self.path)


def write_xdmf(path_h5, path_xdmf=None) -> str | None:
    """Write the XDMF view (and its side files) of a run.h5, e.g. of a finished or killed run.

    Returns the XDMF path, or None when the run has no snapshot yet.
    """
    run = read_run(path_h5)
    path_xdmf = os.path.splitext(os.fspath(path_h5))[0] + ".xdmf" if path_xdmf is None else os.fspath(path_xdmf)
    if run.n_snapshots == 0:
        return None
    series = XdmfSeries(path_xdmf, run.mesh)
    for i in range(run.n_snapshots):
        s = run.snapshot(i)
        series.add(i, s["time"], s["step"], s["displacement"], cell_fields(run.mesh, s, run.plane), write_xml=False)
    series.write()
    return path_xdmf


# ------------------------------------------------------------------------------ reader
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
    if flags & _FLAG_SWMR_WRITE:
        return h5py.File(path, "r", swmr=True), True
    raise RunFileError(f"{path}: written by a writer that is {'still running' if alive else 'gone'} "
                       "and not in SWMR mode; recover(path) clears the write mark of a dead writer's file")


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
        f, _ = _open_for_read(self.path, self.recover_dead)
        with f:
            g = f["snapshots"]
            out = {k: g[k][i] for k in SNAPSHOT_FIELDS}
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

    def series(self, name: str) -> np.ndarray:
        """A whole snapshot dataset (k, ...) (e.g. "joint_state"), the complete snapshots only."""
        f, _ = _open_for_read(self.path, self.recover_dead)
        with f:
            return f["snapshots"][name][: self.n_snapshots]


def read_run(path, recover: bool = True) -> Run:
    """Read a run.h5: finished, still being written (SWMR read), or killed.

    A killed run's "open for writing" mark is cleared (see `recover`) when its writer is
    certainly dead and recover=True, so other tools open the file afterwards too; only
    complete snapshots and history rows (those whose commit marker was written) count.
    """
    path = os.fspath(path)
    f, swmr = _open_for_read(path, recover)
    with f:
        attrs = _decode_attrs(f.attrs)
        if attrs.get("format") != FORMAT:
            raise RunFileError(f"{path} is not a warpfdem run file (format {attrs.get('format')!r})")
        mesh = {k: f["mesh"][k][()] for k in f["mesh"]}
        history = {}
        hg = f["history"]
        if HISTORY_MARKER in hg:
            cols = json.loads(hg.attrs["columns"])
            marker = hg[HISTORY_MARKER][()]
            lens = [len(hg[c]) for c in cols]
            k = min([len(marker)] + lens)
            bad = np.nonzero(marker[:k] < 0)[0]
            k = int(bad[0]) if len(bad) else k
            history = {c: hg[c][:k] for c in cols}
        sg = f["snapshots"]
        if "step" in sg:
            steps = sg["step"][()]
            k = min(len(sg[c]) for c in SNAPSHOT_FIELDS)
            bad = np.nonzero(steps[:k] < 0)[0]
            k = int(bad[0]) if len(bad) else k
            steps = steps[:k]
            times = sg["time"][:k]
        else:
            steps, times = np.zeros(0, np.int64), np.zeros(0)
    return Run(path=path, attrs=attrs, mesh=mesh, history=history, times=times, steps=steps,
               plane=attrs.get("plane", "strain"), complete=bool(attrs.get("complete", 0)), swmr=swmr,
               recover_dead=recover)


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
    tmp = os.fspath(path) + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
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
