"""Device memory: estimate what a scene allocates, and refuse one that cannot fit, before any work.

:func:`estimate` sums the arrays that Model, State, Control, Solver and Contact (broad phase, hash
grid, couple list and friction history) allocate, from the counts of a scene, plus the
largest temporary of an output interval (the stress and energy fields). It leaves out
what does not scale with the scene (CUDA context, kernel modules) and the growth of the
couple list beyond its initial capacity (4 couples per triangle) during a run.

:func:`check` compares it with the memory available on the device: CUDA free memory
(``wp.get_device().free_memory``), or MemAvailable of /proc/meminfo for the CPU; the
environment variable ``WARPFDEM_MEMORY_LIMIT`` (bytes, or with a unit: "64MiB", "2GB")
or the ``limit`` argument overrides it (tests, or to keep headroom for other work).
``ModelBuilder.finalize`` calls it before allocating anything on the device.
"""
from __future__ import annotations

import math
import os
import re

from warpfdem.kernels.contact_forces import FRICTION_SLOTS
from warpfdem.kernels.joints import JP_COLUMNS
from warpfdem.kernels.step import split_work_slots

from .errors import ConfigError, DeviceMemoryError
from .layout import Counts, Layout

ENV_LIMIT = "WARPFDEM_MEMORY_LIMIT"
#: contact couples per triangle of the broad phase's initial list (BroadPhase's default capacity)
COUPLES_PER_TRIANGLE = 4

_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9, "t": 1e12, "tb": 1e12,
          "kib": 2 ** 10, "mib": 2 ** 20, "gib": 2 ** 30, "tib": 2 ** 40}


def counts_of(scene: Counts | Layout) -> Counts:
    """The counts the estimate needs: a Counts as it is, or a Layout's (``Layout.counts``)."""
    if isinstance(scene, Counts):
        return scene
    if isinstance(scene, Layout):
        return scene.counts
    raise TypeError(f"memory: expected a warpfdem.layout.Counts or Layout (model.layout), not {type(scene).__name__}")


def breakdown(scene, precision: str = "float32", contact: bool = True, capacity: int | None = None,
              deterministic: bool = False, sort_couples: bool = False) -> dict:
    """Bytes per group (model, state, control, solver, contact, temporaries) of :func:`estimate`."""
    if precision not in ("float32", "float64"):
        raise ConfigError(f"solver.precision = {precision!r}: must be float32 or float64")
    c = counts_of(scene)
    s = 4 if precision == "float32" else 8
    v = 2 * s  # a 2-vector of the scalar type
    i4, i8 = 4, 8
    n, m, ns = c.n_nodes, c.n_triangles, c.n_split
    nc, nsh, nj, nl = c.n_continuous, c.n_shared_nodes, c.n_joints, c.n_loads
    one = lambda k: max(k, 1)  # noqa: E731  arrays allocated with at least one entry
    model = (n * (v + s + i4 + i4)  # X, mass, node_bc, node_bc_prog
             + m * (3 * i4 + i4 + i4)  # tri_nodes, tri_material, tri_rigid
             + ns * (i4 + 3 * i4)  # tri_info, tri_edge_joint
             + nj * (2 * i4 + i4 + v)  # joint_ends, joint_prop, joint_edge
             + nc * (3 * i4 + i4 + 3 * i4)  # cont_tri, cont_mat, corners
             + nsh * (i4 + i4 + 2 * s) + i4  # shared_nodes, corner_start, shared_mass, shared_h
             + nl * (2 * i4 + i4 + v + i4)  # load_nodes, load_kind, load_value, load_prog
             + c.n_materials * 8 * s + one(c.n_joint_props) * JP_COLUMNS * s + c.n_programs * 16)
    state = (5 * n * v  # u, v, f_ext, f_contact, reaction
             + one(2 * nj) * v + one(nj) * (3 * s + i4 + s)  # joint_force, damage, joint_state, mode_ratio
             + one(split_work_slots(ns) + nsh) * 32 + 64)  # work (vec4d per slot), clock, status, flags
    control = n * (i4 + v) + ns * i4  # node_bc, node_bc_vel, tri_info
    solver = 2 * one(3 * nc) * v  # corner_elastic, corner_viscous
    cont = 0
    if contact:
        cap = COUPLES_PER_TRIANGLE * m if capacity is None else int(capacity)
        dim = int(min(1024, max(4, math.ceil(math.sqrt(max(m, 1))))))
        cont = (m * (i4 + 3 * i4 + i4 + 3 * s + s + 3 * i4)  # tri_group, nbr_tri, active, points, radius, corner_vertex
                + one(n) * (i4 + v)  # active_nodes, u_ref
                + one(m) * 4 * i4 + one(n) * 2 * i4 + one(nj) * 3 * i4 + 64  # the active set's masks and scans
                + cap * (2 * i4 + s + 2 * i8 + 2 * i4 + s + i4)  # couples, slip, keys, order, sorted_slip, touching
                + 2 * dim * dim * i4 + 2 * 2 * (3 * one(m) // 2) * i4  # hash grid cells, points
                + one(nj) * (s + 4 * i4 + 3 * s)  # joint_slip, joint_edges, joint_constants
                + c.n_materials * 3 * s + FRICTION_SLOTS * 8 + 64)  # friction_work
        if sort_couples:  # the sorted copy of the couple list (deterministic mode on CUDA)
            cont += cap * (2 * i8 + 2 * i4 + 2 * i4)  # new_keys, new_order, sorted_couples
        if deterministic:  # fixed-order sums: per-slot parts and per-node slot lists
            slots = cap + nj
            cont += (slots * (6 * v + 8 + 2 * 12 * i4)  # parts, friction_parts, node_key, slot
                     + 2 * one(n) * i4 + 256 * 8)  # seg_start, seg_end, friction lanes
    # measurement at an output interval: stress + energy per triangle, mid-step u, kinetic energy
    temporaries = m * (3 * s + 8) + n * (v + 8) + nj * 8
    return dict(model=model, state=state, control=control, solver=solver, contact=cont, temporaries=temporaries)


def estimate(scene, precision: str = "float32", contact: bool = True, capacity: int | None = None,
             deterministic: bool = False, sort_couples: bool = False) -> int:
    """Bytes of device memory a scene allocates (Model + State + Control + Solver + Contact + interval temporaries).

    scene: a Layout (``model.layout``) or a Counts (n_nodes, n_triangles, n_split,
    n_continuous, n_shared_nodes, n_joints, n_loads, ...); contact: whether the solver runs
    contact; capacity: its initial couple-list size (None = 4 per triangle); deterministic,
    sort_couples: the extra arrays of the Solver's deterministic mode (sorted on CUDA).
    """
    return int(sum(breakdown(scene, precision, contact, capacity, deterministic, sort_couples).values()))


def parse_bytes(text) -> int:
    """'123', '64MiB', '1.5 GB' -> bytes."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return int(text)
    mt = re.fullmatch(r"\s*([0-9.eE+]+)\s*([A-Za-z]*)\s*", str(text))
    if not mt or mt.group(2).lower() not in _UNITS:
        raise ConfigError(f"{ENV_LIMIT} = {text!r}: use bytes, optionally with a unit (e.g. 512MiB, 2GB)")
    try:
        return int(float(mt.group(1)) * _UNITS[mt.group(2).lower()])
    except ValueError:
        raise ConfigError(f"{ENV_LIMIT} = {text!r}: not a number") from None


def host_available() -> int:
    """Available host memory [bytes]: MemAvailable of /proc/meminfo, else the free physical pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 1 << 62


def available(device) -> tuple[int, str]:
    """(bytes available, where the number comes from) on a Warp device."""
    env = os.environ.get(ENV_LIMIT)
    if env:
        return parse_bytes(env), f"allowed ({ENV_LIMIT})"
    if getattr(device, "is_cuda", False):
        return int(device.free_memory), "available"
    return host_available(), "available"


def _gib(b) -> str:
    g = b / 2 ** 30
    if g >= 1000:
        return f"{g:,.0f} GiB"
    return f"{g:.3g} GiB" if b >= 2 ** 27 else f"{b / 2 ** 20:.3g} MiB"


def check(scene, device, precision: str = "float32", contact: bool = True, limit=None,
          deterministic: bool = False) -> int:
    """Raise DeviceMemoryError if the scene's estimate exceeds the device's memory; returns the estimate.

    limit: bytes (or a string with a unit) instead of the device's available memory.
    """
    need = estimate(scene, precision, contact, deterministic=deterministic,
                    sort_couples=deterministic and getattr(device, "is_cuda", False))
    if limit is not None:
        have, what = parse_bytes(limit), "allowed (memory_limit)"
    else:
        have, what = available(device)
    if need > have:
        c = counts_of(scene)
        raise DeviceMemoryError(
            f"scene needs ~{_gib(need)} ({need} bytes) on {device}, {_gib(have)} ({have} bytes) {what}: "
            f"{c.n_triangles} triangles, {c.n_nodes} nodes, {c.n_joints} joints, {precision}"
            f"{', contact' if contact else ''}{', deterministic' if deterministic else ''}; "
            f"use a coarser mesh (mesh.element_size)"
            f"{', float32' if precision == 'float64' else ''} or a device with more memory")
    return need
