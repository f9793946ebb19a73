"""The XDMF view of a run, `<stem>.xdmf` beside run.h5, over datasets in run.h5 itself.

A run directory is self-contained: run.h5 + run.xdmf (nothing else) open in ParaView, VTK,
pyvista and meshio, also when the two are copied anywhere (the XDMF names run.h5 by its path
relative to the XDMF file, normally the bare file name).

The XDMF domain holds two temporal collections with the same times, one entry per time (the
writer never lists a time twice: a snapshot written at a time already listed replaces that
entry; readers return an empty grid for a repeated time):

- "cracks": per frame, line cells (VTK_POLY_LINE of 2 nodes, side A's edge of the joint:
  joint_nodes[:, 0:2]) for every joint that is broken or softening (damage > 0), over the
  mesh's points, with cell fields `mode` (0 softening, 1 Mode I, 2 Mode II, 3 mixed),
  `damage`, `break_time [s]` (the time of the first snapshot in which the joint is broken,
  NaN while it is not: the snapshots are the finest record of breaks run.h5 keeps per
  joint; a lab run's crack_events table has the time of the history row that first saw each
  break) and `joint` (the index into /mesh/joint_nodes and crack_events), and the node
  field `displacement [m]`, so Warp By Vector moves the cracks with the triangles. A frame
  without such joints has a grid of 0 cells and no cell fields (empty data items crash or
  fail in the readers).
- "triangles" (last: meshio's TimeSeriesReader reads the last collection): the triangles,
  node field `displacement [m]` (padded to 3 components for Warp By Vector) and cell fields
  `stress_xx [Pa]`, `stress_yy [Pa]`, `stress_xy [Pa]`, `von_mises [Pa]`, `max_damage`,
  `broken_edges`, `tri_kind`, `tri_body`. Stress is tension positive.

Units are in the attribute names (what ParaView lists); the domain's Information elements
repeat the units and the sign convention (no reader shows those).

The data. meshio reads only whole HDF5 datasets (no hyperslab), and ParaView's Xdmf3
readers skip hyperslab attributes ("Skipping unrecognized array type"), while an HDF data
item shorter than its dataset crashes ParaView's XDMF Reader: so every item is a whole
dataset of exactly its size. Each frame is a group `/xdmf/bJJ/sNNNNNN` of run.h5 holding

- virtual datasets (HDF5 VDS, source "." = the same file, so copies and renames keep
  working) over snapshot i: `displacement` (n, 3) = /snapshots/displacement[i] with z = 0,
  `stress_xx`, `stress_yy`, `stress_xy` (m,) = /snapshots/stress[i, :, c]: no copy;
- datasets written with snapshot i: `von_mises`, `max_damage`, `broken_edges` (m,) and
  `crack_nodes` (c, 2), `crack_mode`, `crack_damage`, `crack_break_time`, `crack_joint` (c,).

SWMR (the mode the appends write in) cannot create objects, so a snapshot append creates its
frame in a short non-SWMR part before it turns SWMR on, the way the first snapshot's append
creates the /snapshots datasets. That part modifies only objects no listed frame depends on:
frame i's group was made empty ahead of it, a block at a time (block j, group bJJ made
empty with the file, holds FIRST_BLOCK * 2**j frame groups: 8, 16, 32, ...), so a kill in
it can spoil frame i alone, which is not listed (its snapshot is not committed) and is
made again by the next writer. The XDMF lists a frame only after its append closed. (A
virtual dataset made ahead of its snapshot would be unreadable until then: HDF5 refuses a
mapping beyond its source's extent, so frames are not made ahead.)

Readers, as measured (VTK 9.7 from pip has vtkXdmfReader, not vtkXdmf3Reader; ParaView
5.11 from Debian has both): VTK's vtkXdmfReader, pyvista's XdmfReader and ParaView's "XDMF
Reader" and "Xdmf3ReaderT" return a multiblock of two blocks, "cracks" and "triangles", per
time; "Xdmf3ReaderS" merges them into one multipiece. meshio: `meshio.read` of a temporal
collection exits (SystemExit, by design); `meshio.xdmf.TimeSeriesReader` is the meshio
route, and reads the triangles with their fields frame by frame. While a writer is inside
an append (milliseconds), run.h5 is marked open for writing and a reader opening it then
fails: open it again.
"""
from __future__ import annotations

import json
import os
from xml.sax.saxutils import quoteattr

import h5py
import numpy as np

from .h5safe import write_atomic

#: the view's group in run.h5, and its number of frame blocks (made empty with the group)
GROUP = "xdmf"
N_BLOCKS = 24
#: frames of block 0; block j holds FIRST_BLOCK * 2**j
FIRST_BLOCK = 8
#: bytes reserved per frame (its datasets' HDF5 metadata: ~5 KB measured) and per empty frame group
FRAME_BYTES = 8192
GROUP_BYTES = 1024

FIELD_SIGN_CONVENTION = "tension positive"
JOINT_STATE_VALUES = "0 intact, 1 Mode I, 2 Mode II, 3 mixed"
BREAK_TIME = ("time [s] of the first snapshot in which the joint is broken (NaN: not broken); a lab run's "
              "crack_events table has the time of the history row that first saw the break")

STRESS_COMPONENTS = ("stress_xx", "stress_yy", "stress_xy")
#: a frame's datasets written with its snapshot (the rest are virtual), and their units ("" dimensionless)
WRITTEN = ("von_mises", "max_damage", "broken_edges", "crack_nodes", "crack_mode", "crack_damage",
           "crack_break_time", "crack_joint")
UNITS = dict(displacement="m", stress_xx="Pa", stress_yy="Pa", stress_xy="Pa", von_mises="Pa", max_damage="",
             broken_edges="", crack_nodes="", crack_mode="", crack_damage="", crack_break_time="s", crack_joint="")

#: (XDMF attribute name, frame dataset or /mesh path, center, attribute type)
TRIANGLE_ATTRIBUTES = (
    ("displacement [m]", "displacement", "Node", "Vector"),
    ("stress_xx [Pa]", "stress_xx", "Cell", "Scalar"),
    ("stress_yy [Pa]", "stress_yy", "Cell", "Scalar"),
    ("stress_xy [Pa]", "stress_xy", "Cell", "Scalar"),
    ("von_mises [Pa]", "von_mises", "Cell", "Scalar"),
    ("max_damage", "max_damage", "Cell", "Scalar"),
    ("broken_edges", "broken_edges", "Cell", "Scalar"),
    ("tri_kind", "/mesh/tri_kind", "Cell", "Scalar"),
    ("tri_body", "/mesh/tri_body", "Cell", "Scalar"),
)
CRACK_ATTRIBUTES = (
    ("mode", "crack_mode"),
    ("damage", "crack_damage"),
    ("break_time [s]", "crack_break_time"),
    ("joint", "crack_joint"),
)


# --------------------------------------------------------------------- derived fields
def joint_damage(damage, nj: int) -> np.ndarray:
    """(nj,) the damage of each joint: the largest of its values where damage holds several per
    joint ((nj, k), or nj k flat), else a copy of damage. Column against column: numpy's max
    over a short last axis is far slower (studies/lab_ucs/README.md has the numbers)."""
    d = np.asarray(damage)
    if not nj:
        return np.zeros(0, d.dtype)
    d = d.reshape(nj, -1)
    out = d[:, 0].copy()
    for j in range(1, d.shape[1]):
        np.maximum(out, d[:, j], out=out)
    return out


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
        d = joint_damage(np.asarray(damage, dtype=np.float64), len(je))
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


def update_break_time(break_time, joint_state, time) -> np.ndarray:
    """A copy of break_time (nj,) [s] with `time` for the joints broken now and not before."""
    out = np.array(break_time, dtype=np.float64)
    out[(np.asarray(joint_state).reshape(-1) > 0) & np.isnan(out)] = float(time)
    return out


def break_times(joint_states, times) -> np.ndarray:
    """(nj,) time of the first snapshot (rows of joint_states (k, nj)) in which each joint is broken, else NaN."""
    js = np.asarray(joint_states).reshape(len(times), -1) > 0
    out = np.full(js.shape[1], np.nan)
    hit = js.any(0)
    out[hit] = np.asarray(times, np.float64)[js.argmax(0)[hit]]
    return out


def crack_cells(mesh, damage, joint_state, break_time) -> dict:
    """The crack line cells of one snapshot: the joints broken or softening (damage > 0)."""
    jn = mesh["joint_nodes"]
    nj = len(jn)
    d = np.asarray(damage)
    d = joint_damage(d, nj)
    js = np.asarray(joint_state).reshape(nj)
    idx = np.nonzero((js > 0) | (d > 0))[0]
    return dict(crack_nodes=np.ascontiguousarray(jn[idx, :2], dtype=np.int32), crack_mode=js[idx].astype(np.int8),
                crack_damage=d[idx], crack_break_time=np.asarray(break_time, np.float64).reshape(nj)[idx],
                crack_joint=idx.astype(np.int32))


def frame_arrays(mesh, snap, plane, break_time, dtypes) -> dict:
    """The datasets of a frame written with its snapshot (WRITTEN), in the frame's dtypes."""
    cf = cell_fields(mesh, snap, plane)
    out = dict(von_mises=cf["von_mises"], max_damage=cf["max_damage"], broken_edges=cf["broken_edges"])
    out.update(crack_cells(mesh, snap["damage"], snap["joint_state"], break_time))
    return {k: np.ascontiguousarray(out[k], dtype=dtypes[k]) for k in WRITTEN}


def frame_dtypes(displacement, stress, damage) -> dict:
    """The dtypes of a frame's datasets, from the snapshot datasets' dtypes."""
    st, dm = np.dtype(stress), np.dtype(damage)
    return dict(displacement=np.dtype(displacement), stress_xx=st, stress_yy=st, stress_xy=st, von_mises=st,
                max_damage=dm, broken_edges=np.dtype(np.int8), crack_nodes=np.dtype(np.int32),
                crack_mode=np.dtype(np.int8), crack_damage=dm, crack_break_time=np.dtype(np.float64),
                crack_joint=np.dtype(np.int32))


# ------------------------------------------------------------------------ frames in run.h5
def block_of(i: int) -> int:
    """The block holding frame i: block j holds frames [FIRST_BLOCK (2**j - 1), FIRST_BLOCK (2**(j+1) - 1))."""
    return int(i // FIRST_BLOCK + 1).bit_length() - 1


def block_range(j: int) -> tuple[int, int]:
    return FIRST_BLOCK * (2 ** j - 1), FIRST_BLOCK * (2 ** (j + 1) - 1)


def frame_path(i: int) -> str:
    return f"/{GROUP}/b{block_of(i):02d}/s{i:06d}"


def view_attrs() -> dict:
    """The attributes of the /xdmf group (JSON-encoded dicts by the caller)."""
    return dict(description="per-snapshot frames of the XDMF view (run.xdmf): /xdmf/bJJ/sNNNNNN",
                units=UNITS, sign_convention=f"stress: {FIELD_SIGN_CONVENTION}", break_time=BREAK_TIME,
                crack_mode=f"{JOINT_STATE_VALUES} (0 here: softening, damage > 0)",
                crack_nodes="side A's edge of the joint (joint_nodes[:, 0:2])")


def create_view_group(f, set_attrs):
    """The /xdmf group with its N_BLOCKS empty block groups (set_attrs(h5attrs, dict) writes attributes)."""
    g = f.require_group(GROUP)
    for j in range(N_BLOCKS):
        g.require_group(f"b{j:02d}")
    set_attrs(g.attrs, view_attrs())
    return g


def create_block(f, j: int):
    """Fill block j (group bJJ, made empty with the view group) with its empty frame groups."""
    g = f[GROUP].require_group(f"b{j:02d}")
    start, stop = block_range(j)
    for i in range(start, stop):
        g.require_group(f"s{i:06d}")


def block_exists(f, j: int) -> bool:
    g = f[GROUP]
    name = f"b{j:02d}"
    return name in g and f"s{block_range(j)[1] - 1:06d}" in g[name]


def write_frame(f, i: int, dims, dtypes, arrays: dict):
    """Create frame i's datasets in its (existing, empty or stale) group, not in SWMR mode: the
    virtual datasets over snapshot i and the WRITTEN ones holding `arrays`."""
    n, m, _ = dims
    g = f[frame_path(i)]
    for name in list(g):  # a frame of a snapshot a resumed run cut off
        del g[name]
    du, st = dtypes["displacement"], dtypes["stress_xx"]
    lay = h5py.VirtualLayout(shape=(n, 3), dtype=du)
    lay[:, 0:2] = h5py.VirtualSource(".", "/snapshots/displacement", shape=(i + 1, n, 2), dtype=du)[i]
    g.create_virtual_dataset("displacement", lay, fillvalue=0)
    for c, name in enumerate(STRESS_COMPONENTS):
        lay = h5py.VirtualLayout(shape=(m,), dtype=st)
        lay[:] = h5py.VirtualSource(".", "/snapshots/stress", shape=(i + 1, m, 3), dtype=st)[i, :, c]
        g.create_virtual_dataset(name, lay, fillvalue=np.nan)
    for name in WRITTEN:
        v = np.ascontiguousarray(arrays[name], dtype=dtypes[name])
        if v.size:
            g.create_dataset(name, data=v, fletcher32=True)
        else:  # an empty dataset is chunked (and checksummed) only with an extendible axis
            g.create_dataset(name, shape=v.shape, dtype=v.dtype, maxshape=(None,) + v.shape[1:],
                             chunks=(1,) + v.shape[1:], fletcher32=True)


def frames_in_file(f, k: int):
    """(blocks that exist [bool per block], crack cells of frames 0..k-1 (None: no frame)) of an open run.h5."""
    if GROUP not in f:
        return [False] * N_BLOCKS, [None] * k
    blocks = [block_exists(f, j) for j in range(N_BLOCKS)]
    counts = []
    for i in range(k):
        c = None
        if blocks[block_of(i)]:
            g = f[frame_path(i)]
            if "crack_joint" in g and "von_mises" in g:
                c = int(g["crack_joint"].shape[0])
        counts.append(c)
    return blocks, counts


def drop_frames(f, start: int):
    """Empty the frames >= start (a resumed run cut its snapshots back to `start`)."""
    if GROUP not in f:
        return
    g = f[GROUP]
    for j in range(block_of(start), N_BLOCKS):
        name = f"b{j:02d}"
        if name not in g:
            continue
        for s in g[name]:
            if int(s[1:]) >= start:
                fr = g[name][s]
                for d in list(fr):
                    del fr[d]


# ------------------------------------------------------------------------------ the XML
def _xdmf_type(dtype):
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.unsignedinteger):
        kind = "UInt"
    elif np.issubdtype(dtype, np.integer):
        kind = "Int"
    else:
        kind = "Float"
    return kind, dtype.itemsize


class XdmfSeries:
    """run.xdmf: the frames listed (one per time), rewritten whole (temporary name + rename) per snapshot.

    path_xdmf: the XDMF file; path_h5: the run.h5 it refers to (by its path relative to the
    XDMF file's folder); dims = (n nodes, m triangles); dtypes: a frame's dataset dtypes
    (frame_dtypes), settable later (before the first write) as `series.dtypes`.
    """

    def __init__(self, path_xdmf, path_h5, dims, dtypes=None):
        self.path = os.fspath(path_xdmf)
        here = os.path.dirname(os.path.abspath(self.path))
        self.h5 = os.path.relpath(os.path.abspath(os.fspath(path_h5)), here).replace(os.sep, "/")
        self.n_nodes, self.n_triangles = int(dims[0]), int(dims[1])
        self.dtypes = dtypes
        self.frames = {}  # index -> (time, step, number of crack cells)
        self._text = {}  # index -> ((time, step, cracks), (cracks grid, triangles grid)): made once

    def add(self, index, time, step, n_cracks, write: bool = True):
        """List frame `index` (snapshot index) at `time`, replacing any frame listed at that time or index."""
        time = float(time)
        for j in [j for j, e in self.frames.items() if j == index or e[0] == time]:
            del self.frames[j]
        self.frames[int(index)] = (time, int(step), int(n_cracks))
        if write:
            self.write()

    def truncate(self, k: int):
        """Drop the frames of snapshots >= k."""
        for j in [j for j in self.frames if j >= k]:
            del self.frames[j]

    def listed(self) -> list[tuple[int, float, int]]:
        """(index, time, step) of the frames listed, in time order: each time once."""
        return sorted(((i, t, s) for i, (t, s, _) in self.frames.items()), key=lambda e: (e[1], e[0]))

    def _item(self, dims, dtype, path) -> str:
        kind, prec = _xdmf_type(dtype)
        return (f'<DataItem Dimensions="{dims}" NumberType="{kind}" Precision="{prec}" '
                f'Format="HDF">{self.h5}:{path}</DataItem>')

    def _geometry(self) -> str:
        return (f'        <Geometry GeometryType="XY">{self._item(f"{self.n_nodes} 2", np.float64, "/mesh/points")}'
                "</Geometry>")

    def _attribute(self, name, center, kind, dims, dtype, path) -> str:
        return (f'        <Attribute Name="{name}" AttributeType="{kind}" Center="{center}">'
                f"{self._item(dims, dtype, path)}</Attribute>")

    def _triangles(self, i, time, step) -> str:
        n, m, fp = self.n_nodes, self.n_triangles, frame_path(i)
        lines = [f'      <Grid Name="triangles_{i:06d}" GridType="Uniform">',
                 f'        <Time Value="{time!r}"/>',
                 f'        <Topology TopologyType="Triangle" NumberOfElements="{m}">'
                 f'{self._item(f"{m} 3", np.int32, "/mesh/triangles")}</Topology>',
                 self._geometry()]
        for name, ds, center, kind in TRIANGLE_ATTRIBUTES:
            if ds.startswith("/"):
                lines.append(self._attribute(name, center, kind, m, np.int32, ds))
            elif ds == "displacement":
                lines.append(self._attribute(name, center, kind, f"{n} 3", self.dtypes[ds], f"{fp}/{ds}"))
            else:
                lines.append(self._attribute(name, center, kind, m, self.dtypes[ds], f"{fp}/{ds}"))
        lines.append("      </Grid>")
        return "\n".join(lines)

    def _cracks(self, i, time, step, c) -> str:
        n, fp = self.n_nodes, frame_path(i)
        lines = [f'      <Grid Name="cracks_{i:06d}" GridType="Uniform">',
                 f'        <Time Value="{time!r}"/>']
        if c:
            lines.append(f'        <Topology TopologyType="Polyline" NodesPerElement="2" NumberOfElements="{c}">'
                         f'{self._item(f"{c} 2", np.int32, fp + "/crack_nodes")}</Topology>')
        else:  # no data item: a zero-size one crashes or fails the readers
            lines.append('        <Topology TopologyType="Polyline" NodesPerElement="2" NumberOfElements="0"/>')
        lines.append(self._geometry())
        lines.append(self._attribute("displacement [m]", "Node", "Vector", f"{n} 3", self.dtypes["displacement"],
                                     f"{fp}/displacement"))
        if c:
            for name, ds in CRACK_ATTRIBUTES:
                lines.append(self._attribute(name, "Cell", "Scalar", c, self.dtypes[ds], f"{fp}/{ds}"))
        lines.append("      </Grid>")
        return "\n".join(lines)

    def xml(self) -> str:
        info = dict(
            units=json.dumps({**{a[0]: UNITS.get(a[1], "") for a in TRIANGLE_ATTRIBUTES}, "time": "s",
                              "break_time [s]": "s"}),
            sign_convention=f"stress: {FIELD_SIGN_CONVENTION}",
            break_time=BREAK_TIME,
            cracks="line cells of the joints broken or softening (damage > 0), on side A's edge; mode: "
                   f"{JOINT_STATE_VALUES} (0 here: softening); joint: index into /mesh/joint_nodes",
            source=self.h5)
        listed = self.listed()
        for i, t, s in listed:
            key = self.frames[i]
            if self._text.get(i, (None,))[0] != key:
                self._text[i] = (key, (self._cracks(i, t, s, key[2]), self._triangles(i, t, s)))
        lines = ['<?xml version="1.0" encoding="utf-8"?>',
                 '<Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">',
                 "  <Domain>"]
        lines += [f"    <Information Name={quoteattr(k)} Value={quoteattr(v)}/>" for k, v in info.items()]
        lines.append('    <Grid Name="cracks" GridType="Collection" CollectionType="Temporal">')
        lines += [self._text[i][1][0] for i, _, _ in listed]
        lines.append("    </Grid>")
        lines.append('    <Grid Name="triangles" GridType="Collection" CollectionType="Temporal">')
        lines += [self._text[i][1][1] for i, _, _ in listed]
        lines += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
        return "\n".join(lines)

    def write(self):
        """(Re)write the XDMF file listing the frames added so far (temporary name + rename)."""
        write_atomic(self.path, self.xml().encode("utf-8"), "writing the XDMF file")


def remove_side_files(path_xdmf):
    """Remove `<stem>_xdmf/` of an earlier warpfdem version's XDMF view (its side files), if present."""
    path_xdmf = os.fspath(path_xdmf)
    d = os.path.join(os.path.dirname(os.path.abspath(path_xdmf)),
                     os.path.splitext(os.path.basename(path_xdmf))[0] + "_xdmf")
    if not os.path.isdir(d):
        return
    try:
        for name in os.listdir(d):
            if name.endswith(".h5") or name.endswith(".tmp"):
                os.unlink(os.path.join(d, name))
        os.rmdir(d)
    except OSError:
        pass  # not ours to insist on
