"""Pictures of a run: the stress-strain curve and the fractured specimen, headless.

`stress_strain_png` draws with matplotlib (Agg). `fracture_png` and `animation` draw the
deformed specimen with pyvista off-screen when VTK can open an off-screen OpenGL context,
and otherwise with matplotlib (the same picture: field, colour bar, broken joints by mode,
legend, scale bar), so a picture is always produced.

Headless VTK. The VTK >= 9.4 wheels choose the OpenGL window at run time: X11 if a
display is reachable, else EGL (libEGL plus a Mesa or NVIDIA driver: software llvmpipe
works without a GPU), else OSMesa (libOSMesa). Which of these works is a property of the
machine, and a failed OpenGL start can abort the process instead of raising, so the
first picture of a process probes each candidate in a child process and keeps the first
that draws (setting VTK_DEFAULT_OPENGL_WINDOW for this process); if none draws, a log
line says so and matplotlib is used. WARPFDEM_RENDER=pyvista|matplotlib|auto forces the
choice (default auto). On the project's machines (Debian, no display, no GPU) the EGL
window works through the system's libegl1 + libegl-mesa0 (Mesa llvmpipe); these are OS
packages, not pip ones, so a machine without them gets the matplotlib pictures.

The command line (`warpfdem render run.h5 ...`) is in warpfdem.cli.
"""
from __future__ import annotations

import logging
import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass

import numpy as np

from . import io as runio
from .xdmf import joint_damage

log = logging.getLogger("warpfdem.render")

#: joint_state -> (legend label, RGB); Mode I red, Mode II blue, mixed green
MODE_STYLE = {
    runio.JOINT_MODE_I: ("Mode I (tensile)", (1.0, 0.0, 0.0)),
    runio.JOINT_MODE_II: ("Mode II (shear)", (0.0, 0.0, 1.0)),
    runio.JOINT_MIXED: ("mixed mode", (0.0, 0.7, 0.0)),
}
RIGID_COLOR = (0.62, 0.62, 0.62)

#: field -> (label, unit, factor from SI, colour map, signed)
FIELDS = {
    "von_mises": ("von Mises stress", "MPa", 1e-6, "viridis", False),
    "stress_xx": ("stress xx", "MPa", 1e-6, "PuOr_r", True),
    "stress_yy": ("stress yy", "MPa", 1e-6, "PuOr_r", True),
    "stress_xy": ("shear stress xy", "MPa", 1e-6, "PuOr_r", True),
    "damage": ("joint damage (max on edges)", "-", 1.0, "viridis", False),
    "broken_edges": ("broken edges per triangle", "-", 1.0, "viridis", False),
    "displacement": ("displacement magnitude", "mm", 1e3, "viridis", False),
}
ALIASES = {"max_damage": "damage", "vm": "von_mises", "mises": "von_mises", "sxx": "stress_xx",
           "syy": "stress_yy", "sxy": "stress_xy", "u": "displacement"}

FIELD_CHOICES = tuple(FIELDS)

DEFAULT_SIZE = (1200, 900)


# ----------------------------------------------------------------------- backend choice
_PROBE = r"""
import sys
import numpy as np
import pyvista as pv
p = pv.Plotter(off_screen=True, window_size=(64, 48))
p.set_background("white")
tri = pv.PolyData(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.]]), faces=np.array([3, 0, 1, 2]))
p.add_mesh(tri, color=(1.0, 0.0, 0.0), lighting=False)
p.view_xy()
img = p.screenshot(None, return_img=True)
red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
print("WINDOW", type(p.ren_win).__name__, int(red.sum()))
p.close()
sys.exit(0 if red.sum() > 50 else 3)
"""

_backend: str | None = None
_backend_note = ""


def _probe(window: str | None, timeout: float = 120.0):
    env = dict(os.environ)
    if window:
        env["VTK_DEFAULT_OPENGL_WINDOW"] = window
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except (subprocess.TimeoutExpired, OSError) as err:
        return False, f"{window or 'default'}: {err}"
    ok = r.returncode == 0 and "WINDOW" in r.stdout
    text = re.sub(r"\x1b\[[0-9;]*m", "", r.stdout if ok else r.stderr)
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    why = next((ln for ln in reversed(lines) if "ERR" in ln or "WARN" in ln or "Error" in ln), None) \
        if not ok else None
    why = (why or (lines[-1] if lines else f"exit status {r.returncode}")).split("| ")[-1]
    return ok, f"{window or 'default'}: {'ok' if ok else 'failed'} ({why[:160]})"


def render_backend(refresh: bool = False) -> str:
    """"pyvista" or "matplotlib": what fracture pictures are drawn with in this process."""
    global _backend, _backend_note
    if _backend is not None and not refresh:
        return _backend
    choice = os.environ.get("WARPFDEM_RENDER", "auto").strip().lower() or "auto"
    if choice not in ("auto", "pyvista", "matplotlib"):
        raise ValueError(f"WARPFDEM_RENDER={choice!r}: use pyvista, matplotlib or auto")
    if choice == "matplotlib":
        _backend, _backend_note = "matplotlib", "WARPFDEM_RENDER=matplotlib"
        return _backend
    try:
        import pyvista  # noqa: F401
    except ImportError as err:
        _backend, _backend_note = "matplotlib", f"pyvista not importable ({err})"
    else:
        if os.environ.get("VTK_DEFAULT_OPENGL_WINDOW"):
            candidates = [os.environ["VTK_DEFAULT_OPENGL_WINDOW"]]
        elif os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            candidates = [None, "vtkEGLRenderWindow", "vtkOSOpenGLRenderWindow"]
        else:
            candidates = ["vtkEGLRenderWindow", "vtkOSOpenGLRenderWindow"]
        notes = []
        _backend = "matplotlib"
        for window in candidates:
            ok, note = _probe(window)
            notes.append(note)
            if ok:
                if window:
                    os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = window
                _backend = "pyvista"
                break
        _backend_note = "; ".join(notes)
    if _backend == "matplotlib":
        msg = (f"pyvista off-screen rendering is not available here ({_backend_note}); "
               "fracture pictures are drawn with matplotlib instead")
        if choice == "pyvista":
            raise RuntimeError(msg)
        log.warning(msg)
    else:
        log.info("fracture pictures drawn with pyvista off-screen (%s)", _backend_note)
    return _backend


# --------------------------------------------------------------------------- the data
class _ArrayRun:
    """read_run's interface over plain arrays (one frame or a leading time axis)."""

    def __init__(self, d: dict):
        self.mesh, self.plane = runio.mesh_arrays(d)
        self.history = d.get("history", {})
        u = np.asarray(d["displacement"])
        self._frames = u.ndim == 3
        self._d = d
        k = len(u) if self._frames else 1
        self.n_snapshots = k
        self.times = np.asarray(d.get("time", np.zeros(k)), dtype=float).reshape(k)
        self.steps = np.asarray(d.get("step", np.zeros(k)), dtype=np.int64).reshape(k)

    def frame_index(self, frame):
        i = frame + self.n_snapshots if frame < 0 else frame
        if not 0 <= i < self.n_snapshots:
            raise IndexError(f"frame {frame} out of range ({self.n_snapshots} frames)")
        return i

    def snapshot(self, frame=-1):
        i = self.frame_index(frame)
        nj = len(self.mesh["joint_nodes"])

        def get(k, default):
            if k not in self._d:
                return default
            a = np.asarray(self._d[k])
            return a[i] if self._frames else a

        s = dict(displacement=get("displacement", None), stress=get("stress", np.zeros((len(self.mesh["triangles"]), 3))),
                 damage=get("damage", np.zeros(nj)), joint_state=get("joint_state", np.zeros(nj, np.int8)),
                 mode_ratio=get("mode_ratio", np.zeros(nj)), time=float(self.times[i]), step=int(self.steps[i]), index=i)
        d = np.asarray(s["damage"])
        s["damage"] = joint_damage(d, nj)
        return s


def _as_run(run):
    if isinstance(run, (str, os.PathLike)):
        return runio.read_run(run)
    if isinstance(run, dict):
        return _ArrayRun(run)
    return run


def field_name(field):
    name = ALIASES.get(field, field)
    if name not in FIELDS:
        raise ValueError(f"unknown field {field!r}: choose from {sorted(FIELDS)}")
    return name


def _cell_values(run, snap, field) -> np.ndarray:
    """The field per triangle, in display units."""
    label, unit, factor, _, _ = FIELDS[field]
    mesh = run.mesh
    if field == "displacement":
        mag = np.linalg.norm(np.asarray(snap["displacement"], dtype=np.float64), axis=1)
        v = mag[mesh["triangles"]].mean(1)
    else:
        cf = runio.cell_fields(mesh, snap, run.plane)
        v = cf["max_damage" if field == "damage" else field]
    return np.asarray(v, dtype=np.float64) * factor


def _nice(x, down=True):
    """1, 2 or 5 x 10^k at or below (above) x."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    for m in ((5, 2, 1) if down else (1, 2, 5, 10)):
        c = m * 10.0 ** e
        if (down and c <= x * (1 + 1e-9)) or (not down and c >= x * (1 - 1e-9)):
            return c
    return 10.0 ** e if down else 10.0 ** (e + 1)


def auto_deform_scale(points, u, target=0.05) -> float:
    """A round magnification that makes the deformation (less the mean translation) ~target x the size."""
    points = np.asarray(points, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    size = float(np.ptp(points, axis=0).max()) if len(points) else 1.0
    rel = np.linalg.norm(u - np.median(u, axis=0), axis=1)
    mag = float(np.percentile(rel, 99.5)) if len(rel) else 0.0
    if not mag > 0:
        return 1.0
    return max(1.0, _nice(target * size / mag))


@dataclass
class _Picture:
    """Everything one frame needs, backend-neutral."""

    x: np.ndarray          # deformed points (n, 2) [m]
    tri: np.ndarray        # (m, 3)
    deformable: np.ndarray  # bool (m,)
    values: np.ndarray     # (m,) display units
    clim: tuple
    cmap: str
    bar_title: str
    segments: dict         # mode -> (k, 2, 2) [m]
    counts: dict           # mode -> count
    bounds: tuple          # xmin, xmax, ymin, ymax [m] of the view
    bar_len: float         # scale bar length [m]
    title: str


def _segments(mesh, x, joint_state):
    jn = mesh["joint_nodes"]
    js = np.asarray(joint_state).reshape(-1)[: len(jn)]
    out, counts = {}, {}
    for mode in MODE_STYLE:
        sel = js == mode
        counts[mode] = int(sel.sum())
        j = jn[sel]
        out[mode] = np.stack([0.5 * (x[j[:, 0]] + x[j[:, 3]]), 0.5 * (x[j[:, 1]] + x[j[:, 2]])], 1) if len(j) \
            else np.zeros((0, 2, 2))
    return out, counts


def _bounds(x):
    lo, hi = x.min(0), x.max(0)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _clim(field, values):
    if field == "damage":
        return (0.0, 1.0)
    if field == "broken_edges":
        return (0.0, 3.0)
    v = values[np.isfinite(values)]
    if not len(v):
        return (0.0, 1.0)
    if FIELDS[field][4]:
        a = float(np.abs(v).max()) or 1.0
        return (-a, a)
    hi = float(v.max())
    return (0.0, hi if hi > 0 else 1.0)


def _picture(run, frame, field, deform_scale, clim=None, bounds=None) -> _Picture:
    field = field_name(field)
    snap = run.snapshot(frame)
    mesh = run.mesh
    u = np.asarray(snap["displacement"], dtype=np.float64)
    scale = auto_deform_scale(mesh["points"], u) if deform_scale in (None, "auto") else float(deform_scale)
    x = mesh["points"] + scale * u
    kind = mesh["tri_kind"]
    deformable = kind != 2
    values = _cell_values(run, snap, field)
    label, unit, _, cmap, _ = FIELDS[field]
    if clim is None:
        clim = _clim(field, values[deformable])
    segs, counts = _segments(mesh, x, snap["joint_state"])
    b = bounds or _bounds(x)
    bar = _nice(0.25 * (b[1] - b[0]))
    t = snap["time"]
    tstr = f"{t * 1e3:.4g} ms" if t < 1.0 else f"{t:.4g} s"
    title = f"{label}, step {snap['step']}, t = {tstr}, deformation x{scale:g}"
    return _Picture(x=x, tri=mesh["triangles"], deformable=deformable, values=values, clim=tuple(clim), cmap=cmap,
                    bar_title=f"{label} [{unit}]" if unit != "-" else label, segments=segs, counts=counts,
                    bounds=b, bar_len=bar, title=title)


def _bar_label(length_m):
    mm = length_m * 1e3
    return f"{mm:g} mm" if mm >= 0.01 else f"{mm * 1e3:g} um"


# ----------------------------------------------------------------------- matplotlib
@dataclass
class _Layout:
    """Where things go, as figure fractions (0..1 from the bottom left), and the data window."""

    panel: tuple     # left, bottom, width, height of the specimen's axes
    window: tuple    # x0, x1, y0, y1 [m] shown in the panel (equal scales)
    upp: float       # metres per pixel
    bar_x: float     # left edge of the colour bar
    legend: tuple    # left, bottom of the legend block


def _layout(size, bounds) -> _Layout:
    """Fit `bounds` (+ room for the scale bar) into the left part; colour bar and legend beside it."""
    w, h = size
    side = 0.30  # colour bar + legend block
    region = (0.02, 0.06, 1.0 - side - 0.04, 0.84)
    xmin, xmax, ymin, ymax = bounds
    dx, dy = max(xmax - xmin, 1e-12), max(ymax - ymin, 1e-12)
    pad = 0.04 * max(dx, dy)
    xmin, xmax, ymin, ymax = xmin - pad, xmax + pad, ymin - pad - 0.10 * dy, ymax + pad
    upp = max((xmax - xmin) / (region[2] * w), (ymax - ymin) / (region[3] * h))
    pw, ph = (xmax - xmin) / upp / w, (ymax - ymin) / upp / h
    left = max(region[0], 0.5 * (1.0 - (pw + 0.03 + side)))
    bottom = region[1] + 0.5 * (region[3] - ph)
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    window = (cx - 0.5 * pw * w * upp, cx + 0.5 * pw * w * upp, cy - 0.5 * ph * h * upp, cy + 0.5 * ph * h * upp)
    bar_x = left + pw + 0.03
    return _Layout(panel=(left, bottom, pw, ph), window=window, upp=upp, bar_x=bar_x, legend=(bar_x, 0.08))


def _legend_entries(pic):
    out = [(f"{label}: {pic.counts[mode]}", rgb, "line") for mode, (label, rgb) in MODE_STYLE.items()]
    if (~pic.deformable).any():
        out.append(("rigid body", RIGID_COLOR, "box"))
    return out


def _draw_matplotlib(pic: _Picture, size) -> np.ndarray:
    import matplotlib

    from matplotlib import cm, colors
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    w, h = size
    dpi = 100
    fs = max(7.0, 9.0 * min(w / 1200, h / 900) ** 0.5 * 1.25)
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    lay = _layout(size, pic.bounds)
    ax = fig.add_axes(lay.panel)
    x0, x1, y0, y1 = lay.window
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.axis("off")
    norm = colors.Normalize(*pic.clim)
    cmap = matplotlib.colormaps[pic.cmap]
    d = pic.deformable
    polys = pic.x[pic.tri]
    if d.any():
        ax.add_collection(PolyCollection(polys[d], array=pic.values[d], cmap=cmap, norm=norm, edgecolors="face",
                                         linewidths=0.3))
    if (~d).any():
        ax.add_collection(PolyCollection(polys[~d], facecolors=RIGID_COLOR, edgecolors=RIGID_COLOR, linewidths=0.3))
    for mode, (_, rgb) in MODE_STYLE.items():
        seg = pic.segments[mode]
        if len(seg):
            ax.add_collection(LineCollection(seg, colors=[rgb], linewidths=2.0, capstyle="round", zorder=3))
    handles = [Line2D([], [], color=rgb, lw=3 if kind == "line" else 8, label=label)
               for label, rgb, kind in _legend_entries(pic)]
    fig.legend(handles=handles, loc="lower left", bbox_to_anchor=lay.legend, frameon=True, fontsize=fs,
               title="broken joints", title_fontsize=fs, borderaxespad=0.0)
    cax = fig.add_axes([lay.bar_x, 0.42, 0.025, 0.44])
    cb = fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax)
    cb.set_label(pic.bar_title, fontsize=fs)
    cb.ax.tick_params(labelsize=fs * 0.9)
    xmin, xmax, ymin, ymax = pic.bounds
    by = ymin - 0.07 * (ymax - ymin)
    ax.plot([xmin, xmin + pic.bar_len], [by, by], color="black", lw=4, solid_capstyle="butt")
    ax.text(xmin + 0.5 * pic.bar_len, by - 6 * lay.upp, _bar_label(pic.bar_len), ha="center", va="top", fontsize=fs)
    fig.suptitle(pic.title, fontsize=fs * 1.1, y=0.975)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _fit(fs, text, width_px):
    """A VTK font size <= fs at which `text` fits in width_px (VTK text is ~1.2 fs px per character)."""
    return int(max(6, min(fs, width_px / (1.2 * max(len(text), 1)))))


def _draw_pyvista(pic: _Picture, size) -> np.ndarray:
    import pyvista as pv

    w, h = size
    lay = _layout(size, pic.bounds)
    x0, x1, y0, y1 = lay.window
    upp = lay.upp
    # world coordinates of the window's lower left corner (the panel shows lay.window)
    wx0, wy0 = x0 - lay.panel[0] * w * upp, y0 - lay.panel[1] * h * upp

    def world(fx, fy, z=0.0):
        return [wx0 + fx * w * upp, wy0 + fy * h * upp, z]

    fs = int(round(max(7, 12 * min(w / 1200, h / 900) ** 0.5)))
    span = pic.bounds[1] - pic.bounds[0]
    pl = pv.Plotter(off_screen=True, window_size=(w, h))
    try:
        pl.set_background("white")
        pts3 = np.c_[pic.x, np.zeros(len(pic.x))]
        d = pic.deformable

        def tris(sel):
            t = pic.tri[sel]
            return pv.PolyData(pts3, faces=np.c_[np.full(len(t), 3), t].ravel())

        if d.any():
            mesh = tris(d)
            mesh.cell_data["field"] = pic.values[d]
            pl.add_mesh(mesh, scalars="field", cmap=pic.cmap, clim=pic.clim, lighting=False, show_scalar_bar=False)
            # each triangle's outline in its own colour closes the sub-pixel gaps of the
            # exploded mesh (elastic joint openings), as matplotlib's edgecolors="face"
            t = pic.tri[d]
            k = np.arange(3 * len(t)).reshape(-1, 3)
            edges = pv.PolyData(pts3[t.reshape(-1)], lines=np.c_[np.full(3 * len(t), 2), k.ravel(),
                                                                  np.roll(k, -1, axis=1).ravel()].ravel())
            edges.cell_data["field"] = np.repeat(pic.values[d], 3)
            pl.add_mesh(edges, scalars="field", cmap=pic.cmap, clim=pic.clim, lighting=False, line_width=1,
                        show_scalar_bar=False)
            pl.add_scalar_bar(title="", color="black", vertical=True, position_x=lay.bar_x,
                              position_y=0.42, width=0.075, height=0.46, n_labels=5, fmt="%.3g",
                              label_font_size=int(round(1.5 * fs)), unconstrained_font_size=True)  # VTK draws points small
            pl.add_text(pic.bar_title, position=(int(lay.bar_x * w), int(0.895 * h)), color="black",
                        font_size=_fit(fs, pic.bar_title, (0.99 - lay.bar_x) * w))
        if (~d).any():
            pl.add_mesh(tris(~d), color=RIGID_COLOR, lighting=False)
        for mode, (_, rgb) in MODE_STYLE.items():
            seg = pic.segments[mode]
            if len(seg):
                p = np.c_[seg.reshape(-1, 2), np.full(2 * len(seg), 1e-3 * span)]
                k = np.arange(0, 2 * len(seg), 2)
                pl.add_mesh(pv.PolyData(p, lines=np.c_[np.full(len(seg), 2), k, k + 1].ravel()), color=rgb,
                            line_width=3, lighting=False)
        # legend: coloured samples drawn in the world, black labels as 2-D text
        entries = _legend_entries(pic)
        lx, ly = lay.legend
        row = 1.9 * fs / h
        top = ly + row * (len(entries) + 0.8)
        pl.add_text("broken joints", position=(int(lx * w), int((top - 0.2 * row) * h)), color="black", font_size=fs)
        for i, (label, rgb, kind) in enumerate(entries):
            fy = top - row * (i + 1.2)
            a, b = world(lx, fy + 0.3 * row, 2e-3 * span), world(lx + 0.035, fy + 0.3 * row, 2e-3 * span)
            pl.add_mesh(pv.Line(a, b), color=rgb, line_width=4 if kind == "line" else 10, lighting=False)
            pl.add_text(label, position=(int((lx + 0.045) * w), int(fy * h)), color="black", font_size=fs)
        xmin, xmax, ymin, ymax = pic.bounds
        by = ymin - 0.07 * (ymax - ymin)
        pl.add_mesh(pv.Line([xmin, by, 0.0], [xmin + pic.bar_len, by, 0.0]), color="black", line_width=5,
                    lighting=False)
        pl.add_text(_bar_label(pic.bar_len), color="black", font_size=fs,
                    position=(int((xmin + 0.5 * pic.bar_len - wx0) / upp - 2.2 * fs), int((by - wy0) / upp - 2.4 * fs)))
        pl.add_text(pic.title, position="upper_edge", color="black", font_size=_fit(fs, pic.title, 0.95 * w))
        pl.view_xy()
        pl.enable_parallel_projection()
        cx, cy = wx0 + 0.5 * w * upp, wy0 + 0.5 * h * upp
        cam = pl.camera
        cam.focal_point = (cx, cy, 0.0)
        cam.position = (cx, cy, 10.0 * max(span, 1e-9))
        cam.up = (0.0, 1.0, 0.0)
        cam.parallel_scale = 0.5 * h * upp
        pl.renderer.ResetCameraClippingRange()
        img = pl.screenshot(None, return_img=True)
    finally:
        pl.close()
    return np.asarray(img)[..., :3]


def _draw(pic, size, backend):
    backend = backend or render_backend()
    if backend == "pyvista":
        try:
            return _draw_pyvista(pic, size), "pyvista"
        except Exception as err:  # noqa: BLE001 - a broken GL stack must not cost the picture
            log.warning("pyvista rendering failed (%s); drawing with matplotlib instead", err)
    return _draw_matplotlib(pic, size), "matplotlib"


def _save_png(img, path):
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(path)
    return os.fspath(path)


# --------------------------------------------------------------------------- public
def fracture_image(run, frame=-1, field="von_mises", deform_scale="auto", size=DEFAULT_SIZE, backend=None,
                   clim=None, bounds=None):
    """(RGB image (h, w, 3) uint8, backend used) of one frame; see fracture_png."""
    run = _as_run(run)
    pic = _picture(run, frame, field, deform_scale, clim, bounds)
    return _draw(pic, tuple(size), backend)


def fracture_png(run, path, frame=-1, field="von_mises", deform_scale="auto", size=DEFAULT_SIZE, backend=None,
                 clim=None) -> str:
    """The deformed specimen at a snapshot, coloured by a per-triangle field, as a PNG.

    run: a read_run() result, a run.h5 path, or a dict of arrays (the /mesh arrays plus
    displacement (n, 2) or (k, n, 2), stress, damage, joint_state[, time, step]).
    field: von_mises, stress_xx, stress_yy, stress_xy [MPa], damage (largest joint damage
    on the triangle's edges), broken_edges, displacement [mm]. deform_scale: "auto" (a
    round factor making the deformation ~5 % of the specimen, never below 1) or a number;
    the title states it. Broken joints are drawn by mode (I red, II blue, mixed green),
    rigid bodies grey, with a colour bar, legend and scale bar. size: (width, height) px.
    backend: None (auto, see the module docstring), "pyvista" or "matplotlib".
    """
    img, used = fracture_image(run, frame, field, deform_scale, size, backend, clim)
    log.info("%s drawn with %s", path, used)
    return _save_png(img, path)


def animation(run, path_gif, field="von_mises", frames=None, size=(800, 600), fps=8, deform_scale="auto",
              backend=None, max_frames=60) -> str:
    """A GIF of the fracture evolution: the frames (default: all, thinned to max_frames) share
    one deformation scale (that of the last frame), colour limits and view. Written with
    Pillow (a matplotlib dependency)."""
    from PIL import Image

    run = _as_run(run)
    field = field_name(field)
    k = run.n_snapshots
    if frames is None:
        frames = np.unique(np.linspace(0, k - 1, min(k, max_frames)).round().astype(int)).tolist()
    frames = [run.frame_index(f) for f in frames]
    if not frames:
        raise ValueError("animation: no frames")
    last = run.snapshot(frames[-1])
    scale = auto_deform_scale(run.mesh["points"], last["displacement"]) if deform_scale in (None, "auto") \
        else float(deform_scale)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    vmin, vmax = np.inf, -np.inf
    deformable = run.mesh["tri_kind"] != 2
    for f in frames:
        s = run.snapshot(f)
        x = run.mesh["points"] + scale * np.asarray(s["displacement"], dtype=np.float64)
        lo, hi = np.minimum(lo, x.min(0)), np.maximum(hi, x.max(0))
        c = _clim(field, _cell_values(run, s, field)[deformable])
        vmin, vmax = min(vmin, c[0]), max(vmax, c[1])
    bounds = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    images = []
    backend = backend or render_backend()
    for f in frames:
        pic = _picture(run, f, field, scale, (vmin, vmax), bounds)
        img, backend = _draw(pic, tuple(size), backend)
        images.append(Image.fromarray(img).quantize(colors=255, method=Image.Quantize.MEDIANCUT,
                                                    dither=Image.Dither.NONE))
    os.makedirs(os.path.dirname(os.path.abspath(path_gif)), exist_ok=True)
    durations = [int(1000 / fps)] * (len(images) - 1) + [1500]
    images[0].save(path_gif, save_all=True, append_images=images[1:], duration=durations, loop=0)
    log.info("%s: %d frames drawn with %s", path_gif, len(images), backend)
    return os.fspath(path_gif)


def _history_dict(history):
    if isinstance(history, runio.Run):
        history = history.history
    if isinstance(history, (list, tuple)):
        keys = list(history[0]) if history else []
        history = {k: np.array([r[k] for r in history]) for k in keys}
    return {k: np.asarray(v) for k, v in history.items()}


def stress_strain_png(history, path, x="axial_strain", y="axial_stress", extra=None, title=None,
                      size=(900, 640)) -> str:
    """Stress [MPa] against strain, with the lateral strain if recorded, the peak marked,
    broken joints (if recorded) on a second axis; `extra`: a dict or lines of text for a note box.

    history: dict of columns (read_run(...).history), a list of row dicts, or a Run.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h = _history_dict(history)
    if x not in h or y not in h:
        raise KeyError(f"history needs columns {x!r} and {y!r} (has {sorted(h)})")
    strain = h[x].astype(float)
    stress = h[y].astype(float) * 1e-6
    dpi = 100
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    ax.plot(strain * 1e3, stress, color="C0", lw=1.8, label="axial" if x == "axial_strain" else x.replace("_", " "))
    lat = "lateral_strain"
    if x == "axial_strain" and lat in h:
        ax.plot(h[lat].astype(float) * 1e3, stress, color="C1", lw=1.5, ls="--", label="lateral")
    if len(stress) and np.isfinite(stress).any():
        k = int(np.nanargmax(stress))
        ax.plot(strain[k] * 1e3, stress[k], marker="*", ms=14, color="C3", zorder=5, ls="none")
        xs = np.concatenate([strain, h[lat].astype(float)]) if lat in h else strain
        right = strain[k] > 0.5 * (np.nanmin(xs) + np.nanmax(xs))
        peak_note = dict(text=f"peak {stress[k]:.3g} MPa\nat strain {strain[k] * 1e3:.3g}e-3",
                         xy=(strain[k] * 1e3, stress[k]), textcoords="offset points",
                         xytext=(-12 if right else 12, -6), ha="right" if right else "left", va="top", fontsize=9,
                         color="C3", zorder=6, bbox=dict(boxstyle="round,pad=0.2", facecolor="white",
                                                         edgecolor="none", alpha=0.85))
        ax.set_ylim(top=max(ax.get_ylim()[1], 1.08 * stress[k]))
    else:
        peak_note = None
    ax.axhline(0, color="0.7", lw=0.8)
    ax.axvline(0, color="0.7", lw=0.8)
    ax.set_xlabel("strain [1e-3]")
    ax.set_ylabel(f"{y.replace('_', ' ')} [MPa]")
    ax.grid(True, alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if "broken" in h:
        ax2 = ax.twinx()
        ax2.plot(strain * 1e3, h["broken"], color="0.45", lw=1.2, ls=":", label="broken joints")
        ax2.set_ylabel("broken joints", color="0.35")
        ax2.tick_params(axis="y", colors="0.35")
        ax2.set_ylim(bottom=0)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    if peak_note is not None:  # on the top axes, so no curve of the twin axis hides it
        (ax2 if "broken" in h else ax).annotate(**dict(peak_note, xycoords=ax.transData))
    ax.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(handles), fontsize=9,
              frameon=False)
    ax.set_title(title or "stress-strain curve", fontsize=11, pad=24)
    rect = (0, 0, 1, 1)
    if extra:
        lines = [f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in extra.items()] \
            if isinstance(extra, dict) else [str(v) for v in extra]
        per_row = 3
        text = "\n".join("    ".join(lines[i:i + per_row]) for i in range(0, len(lines), per_row))
        fig.text(0.5, 0.012, text, ha="center", va="bottom", fontsize=8.5, color="0.25")
        rect = (0, 0.03 + 0.035 * math.ceil(len(lines) / per_row), 1, 1)
    fig.tight_layout(rect=rect)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=dpi, facecolor="white")
    return os.fspath(path)
