"""Checkpoints: the full dynamic state of a run in one .npz, written atomically, to resume exactly.

What a checkpoint holds (everything a step reads that is not rebuilt from the config):

- every State array: u, v, f_ext, f_contact, reaction, joint_force, damage (with the
  joints' damage history), joint_state, mode_ratio, joint_broke, work, clock_time,
  clock_step, status, and initial_energy / initial_joint_energy;
- the solver's dt;
- with contact: the broad phase's couple list (in its device order: the slip history is
  indexed by slot), count, capacity, u_ref, redetect, max_travel, max_speed, r_max,
  points, radius, the active set (device ids, host mask, broken-joint mask, grid cell
  width), the slip history of every couple and of every broken joint's faces
  (Contact.joint_slip), and friction_work;
- `extra`: a JSON-able dict of the caller's (warpfdem.lab stores the history rows so far,
  the run.h5 row and snapshot counts, the elapsed wall time and the config).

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
import warp as wp

from .errors import ConfigError

FORMAT = "warpfdem-checkpoint"
FORMAT_VERSION = 1

STATE_ARRAYS = ("u", "v", "f_ext", "f_contact", "reaction", "joint_force", "damage", "joint_state", "mode_ratio",
                "joint_broke", "work", "clock_time", "clock_step", "status")
#: BroadPhase device arrays (the hash grid is rebuilt at every detection and not stored)
BROAD_PHASE_ARRAYS = ("couple_list", "count", "u_ref", "max_travel", "max_speed", "redetect", "r_max",
                      "points", "radius", "active", "active_nodes")
#: Contact device arrays (keys, order, sorted_slip are scratch of a re-detection)
CONTACT_ARRAYS = ("slip", "joint_slip", "friction_work")


def fingerprint(model) -> dict:
    """What identifies a scene for a checkpoint: counts, precision, CRC-32 of X and the connectivity."""
    h = model.host
    crc = zlib.crc32(np.ascontiguousarray(h["X"], np.float64).tobytes())
    crc = zlib.crc32(np.ascontiguousarray(h["tri_nodes"], np.int64).tobytes(), crc)
    crc = zlib.crc32(np.ascontiguousarray(h["joint_nodes"], np.int64).tobytes(), crc)
    return dict(n_nodes=model.n_nodes, n_triangles=model.n_triangles, n_joints=model.n_joints,
                precision=model.precision, crc=int(crc))


def save(path, solver, state, extra: dict | None = None) -> str:
    """Write a checkpoint of `state` (and `solver`'s contact) to `path` (.npz) atomically; returns the path.

    extra: a JSON-serialisable dict stored with it (returned by :func:`load`).
    """
    path = os.fspath(path)
    if state.model is not solver.model:
        raise ConfigError("checkpoint.save: the State belongs to another Model than the Solver")
    arrays = {f"state.{k}": getattr(state, k).numpy() for k in STATE_ARRAYS}
    meta = dict(format=FORMAT, format_version=FORMAT_VERSION, model=fingerprint(solver.model), dt=solver.dt,
                initial_energy=state.initial_energy, initial_joint_energy=state.initial_joint_energy,
                contact=solver.contact is not None)
    c = solver.contact
    if c is not None:
        bp = c.bp
        for k in BROAD_PHASE_ARRAYS:
            arrays[f"bp.{k}"] = getattr(bp, k).numpy()
        for k in CONTACT_ARRAYS:
            arrays[f"contact.{k}"] = getattr(c, k).numpy()
        if bp._active_mask is not None:
            arrays["bp.active_mask"] = bp._active_mask
        if bp._broken is not None:
            arrays["bp.broken"] = bp._broken
        meta["broad_phase"] = dict(capacity=bp.capacity, n_active=bp.n_active, cell=bp.cell, buffer=bp.buffer,
                                   active_nodes_count=bp._active_nodes_count, generation=bp.generation,
                                   has_mask=bp._active_mask is not None, has_broken=bp._broken is not None)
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


def _assign(dst, values, what):
    values = np.asarray(values)
    have = dst.numpy()
    if have.shape != values.shape or have.dtype != values.dtype:
        raise ConfigError(f"checkpoint: {what} is {values.dtype}{values.shape}, the scene's is "
                          f"{have.dtype}{have.shape}")
    dst.assign(values)


def _same_total(values, slots):
    """An accumulator of another slot count (an older checkpoint's: one friction-work slot,
    or a work slot per split triangle) as `slots` slots with the same total [J/m]."""
    values = np.asarray(values, np.float64)
    out = np.zeros((slots,) + values.shape[1:], np.float64)
    out[0] = values.sum(axis=0)
    return out


def load(path, solver, state) -> dict:
    """Restore a checkpoint into a State (and the Solver's contact) of the same scene; returns its `extra`.

    The Model, Solver and State are built as for the original run (same config); this
    overwrites their dynamic part. Re-allocates the couple list and slip history if the
    checkpoint's capacity differs, then invalidates the solver's captured graphs.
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
        if meta.get("format_version", 0) > FORMAT_VERSION:
            raise ConfigError(f"{path}: checkpoint format {meta['format_version']} is newer than this warpfdem's")
        fp = fingerprint(model)
        if meta["model"] != fp:
            diff = {k: (meta["model"].get(k), fp[k]) for k in fp if meta["model"].get(k) != fp[k]}
            raise ConfigError(f"checkpoint {path} was written for another scene (checkpoint, this scene: {diff})")
        if meta["contact"] != (solver.contact is not None):
            raise ConfigError(f"checkpoint {path}: written {'with' if meta['contact'] else 'without'} contact, "
                              f"the solver runs {'with' if solver.contact is not None else 'without'}")
        for k in STATE_ARRAYS:
            values = z[f"state.{k}"]
            if k == "work" and len(values) != len(state.work):  # an older slot layout
                values = _same_total(values, state.work.shape[0])
            _assign(getattr(state, k), values, f"state.{k}")
        state.initial_energy = meta["initial_energy"]
        state.initial_joint_energy = meta["initial_joint_energy"]
        solver.dt = float(meta["dt"])
        c = solver.contact
        if c is not None:
            bp, info = c.bp, meta["broad_phase"]
            if abs(info["buffer"] - bp.buffer) > 0:
                raise ConfigError(f"checkpoint {path}: contact buffer {info['buffer']} m, the solver's {bp.buffer} m")
            if info["capacity"] != bp.capacity:
                bp.capacity = int(info["capacity"])
                with wp.ScopedDevice(model.device):
                    bp.couple_list = wp.zeros(bp.capacity, dtype=wp.vec2i)
                c._alloc_history()
                c._history_capacity = bp.capacity
            for k in BROAD_PHASE_ARRAYS:
                _assign(getattr(bp, k), z[f"bp.{k}"], f"broad phase {k}")
            for k in CONTACT_ARRAYS:
                values = z[f"contact.{k}"]
                if k == "friction_work" and values.shape != c.friction_work.shape:
                    values = _same_total(values, c.friction_work.shape[0])
                _assign(getattr(c, k), values, f"contact {k}")
            bp.n_active = int(info["n_active"])
            bp._active_nodes_count = int(info["active_nodes_count"])
            bp.cell = float(info["cell"])
            bp._active_mask = np.array(z["bp.active_mask"]) if info["has_mask"] else None
            bp._broken = np.array(z["bp.broken"]) if info["has_broken"] else None
            bp.generation = int(info["generation"])
            bp._resize_travel_check()
            bp._changed()  # launch sizes and the couple array may differ: recapture
            c._size_launch()  # the couple-force launches, from the restored count
        extra = json.loads(str(z["extra"][()]))
    solver.invalidate_graphs()
    return extra
