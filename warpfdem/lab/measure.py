"""What a rock-mechanics laboratory measures, as pure functions over host arrays.

Nothing here touches a device or a file: the run loop (warpfdem.lab.run) reads the arrays
once per history row (`read_host`) and passes them in, so every rule can be tested on
arrays made by hand.

Sign conventions of the lab curves (ISRM): compression positive. Axial stress is the mean
platen reaction / W (BD: the platen force P per unit thickness / D), axial strain the
change of the platen gap / H, lateral strain the change of the gauge width / W (negative
as the specimen expands), volumetric strain the in-plane (areal) strain
axial + lateral (the out-of-plane strain is zero in plane strain).

Names follow the ISRM suggested methods: E_avg (the slope of the axial stress-strain curve
over 40-60 % of the peak), E_tan50 (the tangent at 50 %), E_sec50 (the secant to 50 %);
nu = -(lateral slope) over the E_avg window; crack initiation (CI: the onset of breakage)
and crack damage (CD: the reversal of the volumetric strain) thresholds; BD tensile
strength bts = 2 P / (pi D).
"""
from __future__ import annotations

import math

import numpy as np

from ..xdmf import joint_damage

#: below this coefficient of determination the elastic window is reported as noisy
ELASTIC_FIT_MIN_R2 = 0.98
#: the E_avg window [fraction of the peak]
E_AVG_WINDOW = (0.4, 0.6)
#: the tangent window around 50 % of the peak
E_TAN_WINDOW = (0.45, 0.55)
#: a BD test is valid (ISRM) when its first Mode I break lies within this fraction of D of the centre
BD_ORIGIN_MAX = 0.25
#: quasi-static thresholds of the loading: top/bottom platen force mismatch, and kinetic energy of the
#: specimen over the work the platens did on it. In studies/loading_rate every case whose peak moved
#: < 1.1 % when the speed was halved stayed below 7 % and 0.4 %; an undamped UCS at 1 m/s reached a
#: kinetic ratio of 3.9 % with a mismatch of 0.02 % (symmetric ringing: the ratio is the sharper test)
MAX_FORCE_MISMATCH = 0.10
MAX_KINETIC_RATIO = 0.01

FRACTURE_MODES = {1: "mode1", 2: "mode2", 3: "mixed"}

#: the unit of every history column (counts and strains have none)
HISTORY_UNITS = {
    "step": "", "time": "s", "platen_force": "N/m", "force_top": "N/m", "force_bottom": "N/m",
    "platen_displacement": "m", "axial_strain": "", "axial_stress": "Pa", "tensile_stress": "Pa",
    "lateral_strain": "", "volumetric_strain": "", "kinetic_specimen": "J/m", "broken": "", "mode1": "",
    "mode2": "", "mixed": "", "softening": "", "kinetic": "J/m", "elastic": "J/m", "joint_elastic": "J/m",
    "fracture": "J/m", "damping": "J/m", "friction": "J/m", "contact_elastic": "J/m", "external_work": "J/m",
    "balance_error": "",
}

#: the columns of the crack-event table, with units
EVENT_COLUMNS = {
    "joint": "", "step": "", "time": "s", "axial_strain": "", "axial_stress": "Pa", "x": "m", "y": "m",
    "length": "m", "mode": "", "mode1_share": "", "energy": "J/m",
}


#: the share of a specimen's joints softening (D > 0, intact) that counts as cracking: a few joints
#: under a BD platen soften from a fifth of the peak on, the UCS's body from about 90 % of it
SOFTENING_ALERT = 0.01


def cracking(row: dict, n_joints: int) -> bool:
    """A history row of a specimen that cracks: a joint broken, or SOFTENING_ALERT of its joints softening
    (the trigger of the history refinement and of the two_speed slow-down)."""
    return row["broken"] > 0 or row["softening"] >= SOFTENING_ALERT * max(n_joints, 1)


#: the State arrays a history row reads
HOST_ARRAYS = ("u", "v", "reaction", "joint_state", "mode_ratio", "damage")


def read_host(state, mirror=None) -> dict:
    """The arrays the measurements read, copied to the host once per row (through `mirror`, a
    warpfdem.state.HostMirror of HOST_ARRAYS, where given: one wait for all of them). u, v and
    reaction may be views valid until the next read; the joint arrays are copies."""
    nj = state.model.n_joints
    a = mirror.read(state) if mirror is not None else {k: getattr(state, k).numpy() for k in HOST_ARRAYS}
    return dict(u=a["u"], v=a["v"], reaction=a["reaction"], joint_state=a["joint_state"][:nj].copy(),
                mode_ratio=a["mode_ratio"][:nj].copy(), damage=joint_damage(a["damage"][:nj], nj))


def fracture_counts(js) -> dict:
    js = np.asarray(js)
    return dict(total=int((js > 0).sum()), mode1=int((js == 1).sum()), mode2=int((js == 2).sum()),
                mixed=int((js == 3).sum()))


def specimen_row(spec, host: dict, mass: np.ndarray) -> dict:
    """One history row of a bound Specimen (without step/time/energies): forces, strains, counts.

    mass: the model's nodal masses [kg/m] (the specimen's kinetic energy).
    """
    u, R = host["u"], host["reaction"]
    force_top = -float(R[spec.top_nodes, 1].sum())  # the specimen pushes the top platen up
    force_bottom = float(R[spec.bottom_nodes, 1].sum())
    force = 0.5 * (force_top + force_bottom)  # [N/m]
    gap_change = float(u[spec.top_nodes[0], 1] - u[spec.bottom_nodes[0], 1])
    row = dict(platen_force=force, force_top=force_top, force_bottom=force_bottom,
               platen_displacement=-gap_change, axial_strain=-gap_change / spec.height,
               axial_stress=force / spec.width)
    if spec.kind == "bd":
        row["tensile_stress"] = 2.0 * force / (math.pi * spec.width)  # at the disc centre (Hondros)
    if len(spec.left_nodes) and len(spec.right_nodes):
        widening = float(u[spec.right_nodes, 0].mean() - u[spec.left_nodes, 0].mean())
        row["lateral_strain"] = -widening / spec.width
        row["volumetric_strain"] = row["axial_strain"] + row["lateral_strain"]
    # counts: broken joints by mode, and softening ones (intact, past their peak traction: D > 0)
    nodes, joints = as_range(spec.specimen_nodes), as_range(spec.joints)
    v = np.asarray(host["v"][nodes], np.float64)
    row["kinetic_specimen"] = 0.5 * float(mass[nodes] @ (v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]))
    js = host["joint_state"][joints]
    counts = fracture_counts(js)
    row.update(broken=counts["total"], mode1=counts["mode1"], mode2=counts["mode2"], mixed=counts["mixed"],
               softening=int(((host["damage"][joints] > 0) & (js == 0)).sum()))
    return row


def as_range(idx: np.ndarray):
    """idx as a slice where it is one ascending run of consecutive indices (a specimen's nodes and
    joints are, in the models build_model makes), else idx itself: the same elements, read without
    the gather, which took most of a lab-scale history row's host time (studies/lab_ucs/README.md)."""
    idx = np.asarray(idx)
    if len(idx) and int(idx[-1]) - int(idx[0]) == len(idx) - 1 and bool(np.all(np.diff(idx) == 1)):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def window_fit(x, y, peak_index, lo=0.4, hi=0.6, ref=None):
    """(slope, R^2) of the least-squares line of y against x over the pre-peak samples where
    ref is lo..hi of its peak; (nan, nan) with fewer than 3 samples there."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ref = y if ref is None else np.asarray(ref, float)
    r, xs, ys = ref[: peak_index + 1], x[: peak_index + 1], y[: peak_index + 1]
    sel = (r >= lo * ref[peak_index]) & (r <= hi * ref[peak_index])
    if sel.sum() < 3:
        return float("nan"), float("nan")
    slope, icpt = np.polyfit(xs[sel], ys[sel], 1)
    res = ys[sel] - (slope * xs[sel] + icpt)
    tot = ys[sel] - ys[sel].mean()
    r2 = 1.0 - float(res @ res) / float(tot @ tot) if float(tot @ tot) > 0 else float("nan")
    return float(slope), r2


def window_slope(x, y, peak_index, lo=0.4, hi=0.6, ref=None):
    """Least-squares slope of y against x over the pre-peak samples where ref is lo..hi of its peak."""
    return window_fit(x, y, peak_index, lo, hi, ref)[0]


def first_crossing(x, y, level, peak_index):
    """x where y first reaches `level` before its peak (linear interpolation); nan if never."""
    y = np.asarray(y, float)[: peak_index + 1]
    above = np.nonzero(y >= level)[0]
    if not len(above):
        return float("nan")
    i = int(above[0])
    if i == 0:
        return float(x[0])
    y0, y1 = y[i - 1], y[i]
    return float(x[i - 1] + (level - y0) / (y1 - y0) * (x[i] - x[i - 1]))


def to_3d(E_app: float, nu_app: float, plane: str) -> tuple[float, float]:
    """(E, nu) of the laboratory (3-D) from plane-strain apparent constants: nu = nu'/(1+nu'),
    E = E'(1 - nu^2) (spec section 6); plane stress: the same."""
    if plane == "strain":
        nu = nu_app / (1.0 + nu_app)
        return E_app * (1.0 - nu * nu), nu
    return E_app, nu_app


def elastic_moduli(strain, stress, lateral, peak_index, plane) -> dict:
    """E_avg, E_tan50, E_sec50 (3-D, and the apparent ones), nu, nu' and the window's R^2."""
    s, e = np.asarray(stress, float), np.asarray(strain, float)
    E_avg, r2 = window_fit(e, s, peak_index, *E_AVG_WINDOW)
    nu_app = float("nan")
    if lateral is not None:
        nu_app = -window_slope(e, lateral, peak_index, *E_AVG_WINDOW, ref=s)
    E_tan, _ = window_fit(e, s, peak_index, *E_TAN_WINDOW)
    half = 0.5 * s[peak_index]
    e50 = first_crossing(e, s, half, peak_index)
    if not math.isfinite(E_tan):  # too few samples in the narrow window: the two around the 50 % crossing
        i = int(np.argmax(s[: peak_index + 1] >= half))
        E_tan = float((s[i] - s[i - 1]) / (e[i] - e[i - 1])) if i > 0 and e[i] != e[i - 1] else float("nan")
    E_sec = half / e50 if math.isfinite(e50) and e50 > 0 else float("nan")
    nu_for = nu_app if math.isfinite(nu_app) else 0.0
    out = dict(apparent_youngs_modulus=E_avg, apparent_poisson_ratio=nu_app, elastic_fit_r2=r2,
               apparent_E_tan50=E_tan, apparent_E_sec50=E_sec)
    out["youngs_modulus"], out["poisson_ratio"] = to_3d(E_avg, nu_app, plane)
    out["E_avg"] = out["youngs_modulus"]
    out["E_tan50"] = to_3d(E_tan, nu_for, plane)[0]
    out["E_sec50"] = to_3d(E_sec, nu_for, plane)[0]
    return out


def elastic_fit_warning(moduli: dict) -> str | None:
    """The warning for an E_avg window that is not straight (R^2 < ELASTIC_FIT_MIN_R2), else None."""
    r2 = moduli["elastic_fit_r2"]
    if not r2 < ELASTIC_FIT_MIN_R2:  # nan (too few samples) gives no warning
        return None
    return (f"youngs_modulus: the stress-strain curve is not straight over 40-60 % of the peak (R^2 = {r2:.3f} < "
            f"{ELASTIC_FIT_MIN_R2}): the specimen rings or yields early; E and nu from this window are unreliable "
            f"(more damping, a slower platen or more history points)")


def crack_thresholds(stress, broken, volumetric, peak_index) -> dict:
    """Crack initiation (the first row with a broken joint) and crack damage (the pre-peak maximum
    of the volumetric strain, where the specimen starts to dilate) [Pa]; nan where not reached."""
    s = np.asarray(stress, float)
    pre = slice(0, peak_index + 1)
    b = np.asarray(broken)[pre]
    ci = float(s[int(np.argmax(b > 0))]) if (b > 0).any() else float("nan")
    cd = cd_strain = float("nan")
    if volumetric is not None:
        v = np.asarray(volumetric, float)[pre]
        k = int(np.argmax(v))
        if k < peak_index:  # a reversal before the peak
            cd, cd_strain = float(s[k]), float(v[k])
    return dict(crack_initiation_stress=ci, crack_damage_stress=cd, crack_damage_volumetric_strain=cd_strain)


#: the stress range [fraction of the peak] over which the quasi-static indicators are taken: the
#: loading up to (not through) the failure, which itself is dynamic in any brittle test
QUASI_STATIC_WINDOW = (0.2, 0.9)


def quasi_static(col: dict, work, peak_index: int) -> dict:
    """Quasi-static indicators of the loading up to the peak (rows with stress in QUASI_STATIC_WINDOW
    of the peak, before it): the largest platen force mismatch |F_top - F_bottom| / F and the largest
    ratio of the specimen's kinetic energy to the work the platens had done on it."""
    s = np.asarray(col["axial_stress"], float)
    lo, hi = QUASI_STATIC_WINDOW
    sel = np.zeros(len(s), bool)
    sel[: peak_index + 1] = (s[: peak_index + 1] >= lo * s[peak_index]) & (s[: peak_index + 1] <= hi * s[peak_index])
    nan = float("nan")
    if not sel.any():
        return dict(force_mismatch=nan, kinetic_ratio=nan, max_force_mismatch=MAX_FORCE_MISMATCH,
                    max_kinetic_ratio=MAX_KINETIC_RATIO, ok=False, rows=0)
    F = np.abs(np.asarray(col["platen_force"], float)[sel])
    mismatch = float((np.abs(col["force_top"][sel] - col["force_bottom"][sel]) / F).max())
    w = np.asarray(work, float)[sel]
    ratio = float((np.asarray(col["kinetic_specimen"], float)[sel] / np.where(w > 0, w, np.inf)).max())
    ok = bool(mismatch <= MAX_FORCE_MISMATCH and ratio <= MAX_KINETIC_RATIO)
    return dict(force_mismatch=mismatch, kinetic_ratio=ratio, max_force_mismatch=MAX_FORCE_MISMATCH,
                max_kinetic_ratio=MAX_KINETIC_RATIO, ok=ok, rows=int(sel.sum()))


def platen_work(force, displacement) -> np.ndarray:
    """Cumulative work of the platens on the specimen [J/m] (trapezoidal, per row)."""
    f, d = np.asarray(force, float), np.asarray(displacement, float)
    if len(f) < 2:
        return np.zeros(len(f))
    return np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(d))])


def crack_length(X, joint_nodes, joint_state) -> float:
    """Total reference length of the broken joints [m]."""
    jn, js = np.asarray(joint_nodes), np.asarray(joint_state)
    broken = js != 0
    return float(np.linalg.norm(X[jn[broken, 1]] - X[jn[broken, 0]], axis=1).sum()) if len(jn) else 0.0


def joint_energy_of_mode(props, mode1_share):
    """[J/m^2] the fracture energy the joint law dissipates after its peak, by the Mode I share of
    its damage at breakage: share G_I + (1 - share) G_II, times 0.386307/k for a Y-Geo
    softening (k = 1/3, which dissipates 1.159 G)."""
    from warpfdem.kernels.joints import JP_G1, JP_G2, JP_SOFTENING

    from ..materials import SOFTENING_AREA

    r = np.clip(np.asarray(mode1_share, float), 0.0, 1.0)
    return (r * props[:, JP_G1] + (1.0 - r) * props[:, JP_G2]) * (SOFTENING_AREA / props[:, JP_SOFTENING])


def new_events(joints, prev_js, js, mode_ratio, X, joint_nodes, joint_props, step, time, row) -> list[dict]:
    """Crack events: the joints of `joints` broken in js but not in prev_js, one dict each
    (EVENT_COLUMNS), stamped with the row's step, time, axial strain and stress.

    energy is the law's fracture energy for the joint's mode mix times its length (what it
    dissipates after its peak); a break is seen at the first row after it, so step and time
    are upper bounds within one history interval.
    """
    jj = joints[(js[joints] > 0) & (prev_js[joints] == 0)]
    if not len(jj):
        return []
    jn = joint_nodes[jj]
    a, b = X[jn[:, 0]], X[jn[:, 1]]
    mid, length = 0.5 * (a + b), np.linalg.norm(b - a, axis=1)
    mode = js[jj]
    share = np.where(mode == 1, 1.0, np.where(mode == 2, 0.0, mode_ratio[jj]))
    energy = joint_energy_of_mode(joint_props[jj], share) * length
    return [dict(joint=int(j), step=int(step), time=float(time), axial_strain=float(row["axial_strain"]),
                 axial_stress=float(row["axial_stress"]), x=float(p[0]), y=float(p[1]), length=float(l),
                 mode=int(m), mode1_share=float(s), energy=float(en))
            for j, p, l, m, s, en in zip(jj, mid, length, mode, share, energy)]


def _first_row(events: list[dict], center, diameter: float):
    """The breaks first seen together (the earliest step's): (step, those events, their distances from the
    centre [D], the index of the middle one by distance)."""
    step = min(e["step"] for e in events)
    group = [e for e in events if e["step"] == step]
    r = [math.hypot(e["x"] - center[0], e["y"] - center[1]) / diameter for e in group]
    return step, group, r, int(np.argsort(r)[len(r) // 2])


def bd_crack_origin(events: list[dict], center, diameter: float, peak_step: int | None = None) -> dict:
    """Where a Brazilian disc's first Mode I break happened: its distance from the centre in D
    (the median over the breaks first seen in the same row) and whether that is within
    BD_ORIGIN_MAX (a valid test, ISRM) or not (the crack started at a platen: invalid).

    With the peak's step: mode1_before_peak, the Mode I breaks up to it. None means the disc had not
    begun to split when it carried its peak: its contact crushed first (the first breaks Mode II under
    the loading), so the peak is not a splitting strength whatever the origin says (a resolved contact
    zone does this: studies/calibration_lab/README.md, session 19). first_break_distance [D] and
    first_break_mode: the first break of any mode (the middle one by distance of its row's breaks)."""
    out = dict(found=False, distance=float("nan"), valid=False, breaks=0, max_distance=BD_ORIGIN_MAX)
    if events:
        _, group, r, i = _first_row(events, center, diameter)
        out.update(first_break_distance=r[i], first_break_mode=int(group[i]["mode"]))
    first = [e for e in events if e["mode"] == 1]
    if peak_step is not None:
        out["mode1_before_peak"] = sum(e["step"] <= peak_step for e in first)
    if not first:
        return out
    step, group, r, i = _first_row(first, center, diameter)
    d = float(np.median(r))
    out.update(found=True, distance=d, x=group[i]["x"] - center[0], y=group[i]["y"] - center[1],
               step=step, breaks=len(group), valid=bool(d <= BD_ORIGIN_MAX))
    return out


def fracture_patterns(X, joint_nodes, joint_state, kind: str, diameter: float | None = None,
                      center_x: float = 0.0, bins_deg: float = 15.0) -> dict:
    """Fracture-pattern measures of one specimen's joints (reference coordinates X [m]).

    All tests: mode shares (mode I / mode II / mixed of the broken joints) and the
    histogram of the broken joints' orientation, measured from the loading (vertical) axis
    in degrees, 0 (axial) to 90 (horizontal). BD: central_share = share of the broken
    joints whose midpoint lies within |x - center_x| < 0.15 D of the loaded diameter.
    """
    js = np.asarray(joint_state)[: len(joint_nodes)]
    broken = js > 0
    n = int(broken.sum())
    out = dict(broken=n)
    for name, code in (("mode1", 1), ("mode2", 2), ("mixed", 3)):
        out[f"{name}_share"] = float((js == code).sum() / n) if n else float("nan")
    a, b = X[joint_nodes[broken, 0]], X[joint_nodes[broken, 1]]
    d = b - a
    ang = np.degrees(np.arctan2(np.abs(d[:, 0]), np.abs(d[:, 1])))
    edges = np.arange(0.0, 90.0 + 1e-9, bins_deg)
    hist, _ = np.histogram(ang, bins=edges)
    out["orientation_bins_deg"] = edges.tolist()
    out["orientation_counts"] = hist.astype(int).tolist()
    if kind == "bd":
        mid = 0.5 * (a + b)
        D = diameter if diameter else float(X[:, 0].max() - X[:, 0].min())
        out["central_share"] = float((np.abs(mid[:, 0] - center_x) < 0.15 * D).mean()) if n else 0.0
    return out


def cumulative_events(events: list[dict], points: int = 20) -> dict:
    """Cumulative crack-event counts (total and per mode) at `points` axial strains up to the last event."""
    if not events:
        return dict(axial_strain=[], total=[], mode1=[], mode2=[], mixed=[])
    e = np.array([ev["axial_strain"] for ev in events])
    m = np.array([ev["mode"] for ev in events])
    grid = np.linspace(float(e.min()), float(e.max()), points)
    out = dict(axial_strain=grid.tolist(), total=[int((e <= g).sum()) for g in grid])
    for code, name in FRACTURE_MODES.items():
        out[name] = [int(((e <= g) & (m == code)).sum()) for g in grid]
    return out
