"""Specimen: what one laboratory test adds to a ModelBuilder, and its node and joint sets.

A Specimen is built from a LabConfig (its mesh: mesh.file, or generated with gmsh), added
to a builder (`add_to`: its materials, two rigid platens, load programmes, confinement;
shifted along x in a batch) and, once the model is finalized, bound to it (`bind`: the
platen nodes, the lateral gauge nodes, its joints), after which the measurement
functions of `warpfdem.lab.measure` read it.

Conventions: each platen moves towards the specimen at the platen speed after a smooth
ramp (the gap closes at twice that); the lateral gauge is the specimen's side nodes within
0.1 H of mid-height.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .. import mesh as meshmod
from ..errors import ConfigError
from ..model import ModelBuilder
from .config import CUSHION_POISSON, ISRM_JAW_RADIUS_RATIO, LabConfig, cushion_strips, platen_velocity
from .loading import Programme

#: the largest specimen a lab driver builds [triangles]
MAX_TRIANGLES = 2_000_000
#: a specimen outside this extent [m] gets a units warning (a mesh file in mm, test.width = 1e-6)
MIN_EXTENT, MAX_EXTENT = 1e-3, 10.0
#: fewer elements than this across the specimen get a resolution warning
MIN_ELEMENTS_ACROSS = 10
#: a run whose mesh.element_size differs from material.calibrated_element_size by more than this warns
CALIBRATED_SIZE_RTOL = 0.01
#: the lateral gauge: side nodes within this fraction of H of mid-height
GAUGE_HALF_BAND = 0.1


def platen_margin(width: float) -> float:
    """How far [m] each platen reaches beyond the specimen on either side."""
    return 0.1 * width


def _platen(x0, x1, y0, thickness, h):
    nx = max(2, int(math.ceil((x1 - x0) / h - 1e-9)))  # not one more for a specimen shifted by round-off
    return meshmod.structured_rectangle(x1 - x0, thickness, nx, 1, origin=(x0, y0), pattern="alternating")


#: the half-width of a BD jaw's curved face over the disc's radius (a 60 degree arc of the disc:
#: several times the ~10 degree contact arc at failure the ISRM method expects)
JAW_HALF_WIDTH = 0.5

def _jaw(R, Rj, half_width, thickness, h, top: bool, surface=None):
    """A rigid ISRM jaw over (top) or under a disc of radius R centred at the origin: its face is the
    arc of radius Rj > R that touches the disc at (0, +-R); its back is flat, `thickness` beyond
    that point. Structured (nx columns of two triangles, nx even: a face node at x = 0), nodes
    spaced <= h along the face. surface: the disc's boundary nodes (relative to its centre); the
    jaw is moved back until none of them is inside it (the discrete face's chords cut into a
    circle of radius Rj, a mesh file's disc need not have a node at the top)."""
    nx = 2 * max(2, int(math.ceil(half_width / h - 1e-9)))
    x = np.linspace(-half_width, half_width, nx + 1)
    face = (R - Rj) + np.sqrt(Rj * Rj - x * x)  # the top jaw's face; >= the disc's surface, = at x = 0
    if surface is not None and len(surface):
        sx, sy = surface[:, 0], surface[:, 1] if top else -surface[:, 1]
        near = np.abs(sx) <= half_width
        if near.any():
            face += max(0.0, float(np.max(sy[near] - np.interp(sx[near], x, face))))
    back = np.full_like(x, float(face.max()) + thickness)  # face.max(): the face's top, at x = 0
    pts = np.concatenate([np.stack([x, face], 1), np.stack([x, back], 1)])
    i = np.arange(nx)
    lo, hi = i, i + nx + 1  # node i on the face, node i + nx + 1 behind it
    tri = np.concatenate([np.stack([lo, lo + 1, hi + 1], 1), np.stack([lo, hi + 1, hi], 1)])
    if not top:
        pts[:, 1] *= -1.0
        tri = tri[:, ::-1]  # the mirror reverses the orientation
    return meshmod.TriMesh(pts, tri)


def _shift(m, dx, dy):
    return meshmod.TriMesh(m.points + np.array([dx, dy]), m.triangles, m.material, m.body)


def specimen_mesh(cfg: LabConfig) -> meshmod.TriMesh:
    """The specimen's TriMesh (mesh.file, or generated with gmsh)."""
    t, mc = cfg.test, cfg.mesh
    if not mc.file:  # before gmsh: a mesh of millions of triangles takes it minutes and gigabytes
        area = math.pi * t.diameter ** 2 / 4 if t.kind == "bd" else t.width * t.height
        estimate = area / (math.sqrt(3.0) / 4.0 * mc.element_size ** 2)  # equilateral triangles of side h
        if estimate > MAX_TRIANGLES:
            raise ConfigError(f"mesh.element_size = {mc.element_size}: about {estimate:.2g} triangles, more than "
                              f"this driver allows ({MAX_TRIANGLES:.0e})")
    if mc.file:
        m = meshmod.load(mc.file)
    elif t.kind == "bd":
        m = meshmod.disc(t.diameter, mc.element_size, seed=mc.seed, center=(0.0, 0.0))
    else:
        m = meshmod.rectangle(t.width, t.height, mc.element_size, seed=mc.seed)
    if len(m.triangles) > MAX_TRIANGLES:
        raise ConfigError(f"mesh.element_size = {mc.element_size}: {len(m.triangles)} triangles is more than "
                          f"this driver allows ({MAX_TRIANGLES:.0e})")
    return m


def node_band(X, body_of_node, body, ymin, H, xmin, xmax, eps):
    """(left, right) side nodes of `body` within GAUGE_HALF_BAND H of mid-height: the lateral gauge."""
    band = (body_of_node == body) & (np.abs(X[:, 1] - (ymin + 0.5 * H)) <= GAUGE_HALF_BAND * H)
    return np.nonzero(band & (X[:, 0] < xmin + eps))[0], np.nonzero(band & (X[:, 0] > xmax - eps))[0]


@dataclass
class Specimen:
    """One lab-test specimen of a model: its config, mesh, extent, timing and (after bind) node sets."""

    config: LabConfig
    mesh: meshmod.TriMesh
    #: the material of each mesh material id (physical group); missing ids take config.material
    materials: dict = field(default_factory=dict)
    # set by add_to
    bodies: tuple = ()  # (specimen, bottom platen, top platen[, bottom cushion, top cushion]) body ids
    xmin: float = 0.0
    xmax: float = 0.0
    ymin: float = 0.0
    ymax: float = 0.0
    load_start: float = 0.0  # [s] the platens start moving
    ramp: float = 0.0  # [s]
    velocity: float = 0.0  # [m/s] of each platen: the quasi-static speed (test.platen_velocity or automatic)
    programme: object = None  # its loading.Programme (test.loading), set by add_to
    # set by bind
    model: object = None
    top_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    bottom_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    left_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    right_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    joints: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # this specimen's joint indices
    specimen_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    triangles: int = 0

    @classmethod
    def from_config(cls, cfg: LabConfig) -> "Specimen":
        return cls(cfg, specimen_mesh(cfg))

    @property
    def kind(self) -> str:
        return self.config.test.kind

    @property
    def width(self) -> float:
        """[m] loaded width W (BD: the diameter)."""
        return self.xmax - self.xmin

    @property
    def height(self) -> float:
        """[m] gauge height H (BD: the diameter)."""
        return self.ymax - self.ymin

    @property
    def center(self) -> tuple[float, float]:
        return 0.5 * (self.xmin + self.xmax), 0.5 * (self.ymin + self.ymax)

    def span(self) -> tuple[float, float]:
        """[m] x-extent of the specimen with its platens."""
        x0, x1 = float(self.mesh.points[:, 0].min()), float(self.mesh.points[:, 0].max())
        margin = platen_margin(x1 - x0)
        return x0 - margin, x1 + margin

    def shifted(self, dx: float) -> "Specimen":
        return replace(self, mesh=_shift(self.mesh, dx, 0.0))

    def transit_time(self) -> float:
        """[s] a P-wave's transit of the loaded height."""
        mat = self.config.material
        return self.height / math.sqrt(mat.p_wave_modulus(self.config.solver.plane) / mat.density)

    def sanity_warnings(self) -> list[str]:
        """What about this specimen's geometry makes its result doubtful (units, resolution), one line each."""
        cfg, out = self.config, []
        P = self.mesh.points
        extent = float(max(np.ptp(P[:, 0]), np.ptp(P[:, 1]))) if len(P) else 0.0
        where = "mesh.file" if cfg.mesh.file else ("test.diameter" if self.kind == "bd" else "test.width/height")
        if not (MIN_EXTENT <= extent <= MAX_EXTENT):
            out.append(f"{where}: the specimen spans {extent:.3g} m; laboratory specimens span "
                       f"{MIN_EXTENT * 1e3:g} mm to {MAX_EXTENT:g} m (coordinates are read in metres: a file in mm?)")
        size = float(min(np.ptp(P[:, 0]), np.ptp(P[:, 1]))) if len(P) else 0.0
        across = size / cfg.mesh.element_size
        if across < MIN_ELEMENTS_ACROSS:
            out.append(f"mesh.element_size = {cfg.mesh.element_size:g} m: only {across:.1f} elements across the "
                       f"specimen ({len(self.mesh.triangles)} triangles); strengths are mesh-dependent below "
                       f"about {MIN_ELEMENTS_ACROSS} (studies/speed_error)")
        h_cal = cfg.calibrated_element_size
        if h_cal > 0 and abs(cfg.mesh.element_size / h_cal - 1.0) > CALIBRATED_SIZE_RTOL:
            out.append(f"material.calibrated_element_size = {h_cal:g} m: this material was calibrated at that element "
                       f"size, the run uses mesh.element_size = {cfg.mesh.element_size:g} m (strengths are "
                       "mesh-dependent: calibrate at this size, or run at the calibrated one)")
        return out

    def add_to(self, b: ModelBuilder) -> "Specimen":
        """Add the specimen, its two rigid platens, load programmes and confinement to b."""
        cfg = self.config
        t, mat, h = cfg.test, cfg.material, cfg.mesh.element_size
        P = self.mesh.points
        self.xmin, self.xmax = float(P[:, 0].min()), float(P[:, 0].max())
        self.ymin, self.ymax = float(P[:, 1].min()), float(P[:, 1].max())
        W = self.width
        n_mat = int(self.mesh.material.max()) + 1 if len(self.mesh.material) else 1
        mats = [b.add_material(self.materials.get(i, mat)) for i in range(n_mat)]
        platen_mat = b.add_material(replace(mat, fracture_friction_deg=t.platen_friction_deg))
        transit = self.transit_time()
        self.ramp = t.ramp_time if t.ramp_time > 0 else 5.0 * transit
        self.load_start = 0.0
        if t.kind == "biaxial":
            t_conf = t.confining_time if t.confining_time > 0 else 10.0 * transit
            conf = b.add_program(0.0, t_conf)
            self.load_start = 2.0 * t_conf  # ramp, then hold as long
        prog = b.add_program(self.load_start, self.ramp)
        body = b.add_body(self.mesh, mats)
        thick = max(2.0 * h, 0.04 * W)
        margin = platen_margin(W)
        self.velocity = platen_velocity(cfg)  # the quasi-static speed (reported)
        self.programme = Programme(self)  # test.loading: the speed over the test
        v = self.programme.initial_velocity
        loading = t.bd_loading if t.kind == "bd" else "flat"
        cushions = ()
        if loading == "jaws":
            R = 0.5 * W
            Rj = t.jaw_radius or ISRM_JAW_RADIUS_RATIO * R
            cx, cy = self.center
            rim = self.mesh.points[meshmod.boundary_nodes(self.mesh)] - np.array([cx, cy])
            jaw = lambda top: _shift(_jaw(R, Rj, JAW_HALF_WIDTH * R, thick, h, top, rim), cx, cy)  # noqa: E731
            bottom = b.add_body(jaw(False), platen_mat, rigid=True, velocity=(0.0, v), program=prog)
            top = b.add_body(jaw(True), platen_mat, rigid=True, velocity=(0.0, -v), program=prog)
        else:
            y0, y1 = self.ymin, self.ymax
            if loading == "cushion":
                # a soft strip (elastic, never breaks) between each flat platen and the disc
                tc, wc = cushion_strips(t, W)
                cushion_mat = b.add_material(replace(mat, youngs_modulus=t.cushion_youngs_modulus,
                                                     poisson_ratio=CUSHION_POISSON,
                                                     fracture_friction_deg=t.platen_friction_deg))
                cx = self.center[0]
                nx = max(4, int(math.ceil(wc / h - 1e-9)))
                ny = max(2, int(math.ceil(tc / h - 1e-9)))
                strip = lambda y: meshmod.structured_rectangle(wc, tc, nx, ny, origin=(cx - 0.5 * wc, y),  # noqa: E731
                                                               pattern="alternating")
                cushions = (b.add_body(strip(y0 - tc), cushion_mat, breakable=False),
                            b.add_body(strip(y1), cushion_mat, breakable=False))
                y0, y1 = y0 - tc, y1 + tc
            bottom = b.add_body(_platen(self.xmin - margin, self.xmax + margin, y0 - thick, thick, h), platen_mat,
                                rigid=True, velocity=(0.0, v), program=prog)
            top = b.add_body(_platen(self.xmin - margin, self.xmax + margin, y1, thick, h), platen_mat,
                             rigid=True, velocity=(0.0, -v), program=prog)
        if t.kind == "biaxial":
            eps = 1e-6 * W
            xmin, xmax = self.xmin, self.xmax
            lateral = lambda M: (M[:, 0] < xmin + eps) | (M[:, 0] > xmax - eps)  # noqa: E731
            b.add_edge_pressure(lateral, t.confining_pressure, program=conf, body=body)
        self.bodies = (body, bottom, top, *cushions)
        return self

    def bind(self, model) -> "Specimen":
        """The specimen's node and joint sets in a finalized model."""
        X = model.layout.X
        body = model.layout.origin[:, 0]
        spec, bottom, top = self.bodies[:3]
        self.model = model
        self.top_nodes = np.nonzero(body == top)[0]
        self.bottom_nodes = np.nonzero(body == bottom)[0]
        self.specimen_nodes = np.nonzero(body == spec)[0]
        jn = model.layout.joint_nodes
        self.joints = np.nonzero(body[jn[:, 0]] == spec)[0] if len(jn) else np.zeros(0, int)
        self.triangles = int(np.isin(model.layout.tri_body, self.bodies).sum())
        if self.kind != "bd":
            self.left_nodes, self.right_nodes = node_band(X, body, spec, self.ymin, self.height, self.xmin,
                                                          self.xmax, 1e-6 * self.width)
        return self


def build_model(specimens: list[Specimen], device=None, gap: float | None = None):
    """(model, slots) of the specimens side by side along x, each added and bound.

    Slot i spans specimen i with its platens; `gap` [m] separates consecutive slots
    (default: the widest slot's width). The first specimen stays where a single run has it.
    """
    if not specimens:
        raise ConfigError("a lab run needs at least one specimen")
    spans = [s.span() for s in specimens]
    widest = max(b - a for a, b in spans)
    gap = widest if gap is None else float(gap)
    if not (gap >= 0 and math.isfinite(gap)):
        raise ConfigError(f"batch gap = {gap!r}: must be >= 0 [m]")
    sc = specimens[0].config.solver
    b = ModelBuilder(plane=sc.plane)
    slots, left = [], spans[0][0]
    for i, (s, (a, c)) in enumerate(zip(specimens, spans)):
        if i:
            specimens[i] = s = s.shifted(left - a)
        s.add_to(b)
        slots.append((left, left + (c - a)))
        left += (c - a) + gap
    dev = None if sc.device == "auto" else sc.device
    model = b.finalize(dev if device is None else device, sc.precision)
    for s in specimens:
        s.bind(model)
    return model, slots
