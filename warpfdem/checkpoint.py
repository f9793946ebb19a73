"""Checkpoints: the full dynamic state of a run in one .npz, written atomically, to resume exactly.

What a checkpoint holds: the `state_dict()` of every object that owns dynamic state, each
under its name, its numpy arrays as ``name.key`` entries of the .npz and its other values
(JSON) in the meta record:

- ``state``: the State (every array a step reads or accumulates, the initial energies);
- ``solver``: the Solver's dt;
- ``control``: the Control's prescribed velocities (a batch stops finished specimens' platens);
- ``contact`` (with contact): slip histories and friction work, and under
  ``contact.broad_phase`` the couple list (in its device order: the slip history is
  indexed by slot), the Verlet reference and the active set;
- `extra`: a JSON-able dict of the caller's (warpfdem.lab stores the history rows so far,
  the run.h5 row and snapshot counts, the elapsed wall time and the config).

This module knows no field of those objects: what a state_dict holds, and how an older
layout of it loads, is its owner's.

The loading programme and every other static input live in the Model, rebuilt from the
config; programme amplitudes are functions of clock_time, which is stored. Nothing in a
run draws random numbers (the mesh seed is in the config). A fingerprint of the model
(counts, precision, a CRC of the reference coordinates and connectivity) is stored and
checked by :func:`load`, so a checkpoint cannot be loaded into another scene.

Taken between two ``Solver.step`` calls (e.g. in a ``Solver.run`` callback), a loaded
checkpoint continues bit-identically on the CPU (every launch is sequential there) and,
with solver.deterministic, on CUDA (fixed-order contact and load sums); in CUDA's fast
mode the float atomics of the contact and load kernels make the continuation equal
within float tolerance only, as two uninterrupted fast CUDA runs are.

Writing: a temporary file in the same folder, fsync, then os.replace, so a kill at any
instant leaves either the previous checkpoint or the new one, never a partial file.
"""
from __future__ import annotations

import json
import os
import zipfile
import zlib

import numpy as np

from .errors import ConfigError

FORMAT = "warpfdem-checkpoint"
#: 2: the objects' state_dicts (1: fixed field lists, written before 2; not read)
FORMAT_VERSION = 2


def _objects(solver, state) -> dict:
    """The objects a checkpoint collects, by name (each has state_dict / load_state_dict)."""
    objs = dict(state=state, solver=solver, control=solver.control)
    if solver.contact is not None:
        objs["contact"] = solver.contact
    return objs


def _flatten(prefix, d, arrays, values):
    """A nested state_dict into ``prefix.key`` entries: arrays for the .npz, the rest for JSON."""
    for k, v in d.items():
        if "." in k:
            raise ValueError(f"state_dict key {k!r} of {prefix}: '.' separates the levels")
        name = f"{prefix}.{k}"
        if isinstance(v, dict):
            _flatten(name, v, arrays, values)
        elif isinstance(v, np.ndarray):
            arrays[name] = v
        else:
            values[name] = v


def _unflatten(prefix, z, values) -> dict:
    """The nested state_dict of `prefix` from the .npz entries and the JSON values."""
    out = {}

    def put(name, v):
        *path, leaf = name[len(prefix) + 1:].split(".")
        d = out
        for p in path:
            d = d.setdefault(p, {})
        d[leaf] = v

    for name in z.files:
        if name.startswith(prefix + "."):
            put(name, z[name])
    for name, v in values.items():
        if name.startswith(prefix + "."):
            put(name, v)
    return out


def fingerprint(model) -> dict:
    """What identifies a scene for a checkpoint: counts, precision, CRC-32 of X and the connectivity."""
    h = model.layout
    crc = zlib.crc32(np.ascontiguousarray(h.X, np.float64).tobytes())
    crc = zlib.crc32(np.ascontiguousarray(h.tri_nodes, np.int64).tobytes(), crc)
    crc = zlib.crc32(np.ascontiguousarray(h.joint_nodes, np.int64).tobytes(), crc)
    return dict(n_nodes=model.n_nodes, n_triangles=model.n_triangles, n_joints=model.n_joints,
                precision=model.precision, crc=int(crc))


def save(path, solver, state, extra: dict | None = None) -> str:
    """Write a checkpoint of `state` (and `solver`'s contact) to `path` (.npz) atomically; returns the path.

    extra: a JSON-serialisable dict stored with it (returned by :func:`load`).
    """
    path = os.fspath(path)
    if state.model is not solver.model:
        raise ConfigError("checkpoint.save: the State belongs to another Model than the Solver")
    arrays, values = {}, {}
    objs = _objects(solver, state)
    for name, obj in objs.items():
        _flatten(name, obj.state_dict(), arrays, values)
    meta = dict(format=FORMAT, format_version=FORMAT_VERSION, model=fingerprint(solver.model), objects=list(objs),
                values=values)
    arrays["meta"] = np.array(json.dumps(meta))
    arrays["extra"] = np.array(json.dumps(extra or {}))
    folder = os.path.dirname(os.path.abspath(path))
    remove_stale_temporaries(path)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:  # e.g. a full disk: the previous checkpoint stays; say which file
        raise OSError(exc.errno, f"{path}: the checkpoint could not be written ({exc.strerror or exc}); "
                                 "the disk may be full (the previous checkpoint is kept)") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    try:  # make the rename itself durable
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:  # pragma: no cover - e.g. file systems without directory fsync
        pass
    return path


def remove_stale_temporaries(path):
    """Remove the temporary files that killed writers of checkpoint `path` left (not this process's)."""
    import glob

    folder, name = os.path.split(os.path.abspath(os.fspath(path)))
    mine = os.path.join(folder, f".{name}.{os.getpid()}.tmp")
    for tmp in glob.glob(os.path.join(glob.escape(folder), f".{glob.escape(name)}.*.tmp")):
        if tmp != mine:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass


def read_extra(path) -> dict:
    """The `extra` dict of a checkpoint, without loading its arrays."""
    try:
        with np.load(os.fspath(path), allow_pickle=False) as z:
            return json.loads(str(z["extra"][()]))
    except (zipfile.BadZipFile, EOFError, KeyError, ValueError, zlib.error) as exc:
        raise ConfigError(f"checkpoint {os.fspath(path)} is damaged ({type(exc).__name__}: {exc}): run again from "
                          "the start (warpfdem run CONFIG --overwrite)") from None


def load(path, solver, state) -> dict:
    """Restore a checkpoint into a State (and the Solver's contact) of the same scene; returns its `extra`.

    The Model, Solver and State are built as for the original run (same config); this
    overwrites their dynamic part (each object's load_state_dict: the contact re-allocates
    its couple list and slip history if the checkpoint's capacity differs, and the solver
    recaptures its graphs).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"checkpoint {path!r} does not exist")
    if state.model is not solver.model:
        raise ConfigError("checkpoint.load: the State belongs to another Model than the Solver")
    try:
        return _load(path, solver, state)
    except (zipfile.BadZipFile, EOFError, KeyError, ValueError, zlib.error) as exc:
        raise ConfigError(f"checkpoint {path} is damaged ({type(exc).__name__}: {exc}): run again from the "
                          "start (warpfdem run CONFIG --overwrite)") from None


def _load(path, solver, state) -> dict:
    model = solver.model
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"][()]))
        if meta.get("format") != FORMAT:
            raise ConfigError(f"{path} is not a warpfdem checkpoint")
        version = meta.get("format_version", 0)
        if version > FORMAT_VERSION:
            raise ConfigError(f"{path}: checkpoint format {version} is newer than this warpfdem's")
        if version < FORMAT_VERSION:
            raise ConfigError(f"checkpoint {path} has format {version}, from an older warpfdem (this one reads "
                              f"{FORMAT_VERSION}): run again from the start (warpfdem run CONFIG --overwrite)")
        fp = fingerprint(model)
        if meta["model"] != fp:
            diff = {k: (meta["model"].get(k), fp[k]) for k in fp if meta["model"].get(k) != fp[k]}
            raise ConfigError(f"checkpoint {path} was written for another scene (checkpoint, this scene: {diff})")
        objs = _objects(solver, state)
        written = "contact" in meta["objects"]
        if written != ("contact" in objs):
            raise ConfigError(f"checkpoint {path}: written {'with' if written else 'without'} contact, "
                              f"the solver runs {'with' if 'contact' in objs else 'without'}")
        missing = sorted(set(objs) - set(meta["objects"]))
        if missing:
            raise ConfigError(f"checkpoint {path} holds no {', '.join(missing)}")
        for name, obj in objs.items():
            try:
                obj.load_state_dict(_unflatten(name, z, meta["values"]))
            except ConfigError as exc:
                raise ConfigError(f"checkpoint {path}: {exc}") from None
        extra = json.loads(str(z["extra"][()]))
    return extra
