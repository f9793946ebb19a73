"""The XDMF view of a run for ParaView and meshio: `<stem>.xdmf` over side files in `<stem>_xdmf/`.

ParaView's and meshio's XDMF readers differ in what they accept (meshio reads only whole
HDF5 datasets, no hyperslabs), and run.h5 is being appended to while the run goes on, so
the XDMF file refers to small side files in `<stem>_xdmf/`: `mesh.h5` and one
`sNNNNNN.h5` per snapshot with the fields ParaView shows (node vector "displacement"
padded to 3 components for Warp By Vector; cell fields stress_xx, stress_yy, stress_xy,
von_mises [Pa], max_damage, broken_edges, tri_kind). Each side file and the XDMF file
itself are made in memory and written to a temporary name, then renamed, so the XDMF is
valid after a kill at any instant, and a full disk leaves no partial file (RunFileError).
"""
from __future__ import annotations

import os

import numpy as np

from .h5safe import h5_image, write_atomic, write_error


def _xdmf_type(a):
    a = np.asarray(a)
    kind = "Int" if np.issubdtype(a.dtype, np.integer) else "Float"
    return kind, a.dtype.itemsize


def _write_h5_atomic(path, arrays: dict):
    write_atomic(path, h5_image(arrays), "writing an XDMF side file")


class XdmfSeries:
    """An XDMF 3 temporal collection over side files in `<stem>_xdmf/`, rewritten per snapshot."""

    CELL_FIELDS = ("stress_xx", "stress_yy", "stress_xy", "von_mises", "max_damage", "broken_edges")

    def __init__(self, path_xdmf, mesh: dict):
        self.path = os.fspath(path_xdmf)
        stem = os.path.splitext(os.path.basename(self.path))[0]
        self.rel_dir = f"{stem}_xdmf"
        self.dir = os.path.join(os.path.dirname(os.path.abspath(self.path)), self.rel_dir)
        try:
            os.makedirs(self.dir, exist_ok=True)
            for name in os.listdir(self.dir):  # leftovers of an earlier run with this name
                if name.endswith(".h5") or name.endswith(".tmp"):
                    os.unlink(os.path.join(self.dir, name))
        except OSError as err:
            raise write_error(self.dir, err, "preparing the XDMF side-file folder") from None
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
        write_atomic(self.path, "\n".join(lines).encode("utf-8"), "writing the XDMF file")


def write_xdmf(path_h5, path_xdmf=None) -> str | None:
    """Write the XDMF view (and its side files) of a run.h5, e.g. of a finished or killed run.

    Returns the XDMF path, or None when the run has no snapshot yet.
    """
    from .io import cell_fields, read_run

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

