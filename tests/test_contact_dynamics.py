"""Contact dynamics through the whole Solver (spec section 5, section 8 "Contact" references).

Four scenes, each checked against an analytic reference with a stated tolerance:

1. Head-on impact of two elastic discs (continuous bodies, no damping, no friction):
   momentum, kinetic energy after separation, and the interpenetration depth against the
   rigid-body penalty estimate.
2. A jointed block with weak joints hitting a rigid wall at 30 m/s, so that every joint
   breaks: no blow-up, no kinetic energy beyond what was put in, energy balance closed.
3. A block sliding to rest on a rigid platen under gravity (phi_f = 30 deg): deceleration
   g tan(phi_f) and friction dissipation = initial kinetic energy.
4. Two triangles meeting tip to tip fast: no energy gain (the Verlet buffer must hold).

Measured on the CPU (float64, Warp 1.19, commit 447e9cf); the numbers are quoted in each
test. Two cases are strict xfails that document contact bugs: bug B (scene 2, energy
created when compressed joints break into contact) and bug A (scene 4, the Verlet buffer is
enforced only every graph_steps steps). Strict: once fixed they XPASS and fail, so remove
the mark then.
"""
import numpy as np
import pytest
import warp as wp

import warpfdem as wf
from warpfdem import TriMesh, mesh

wp.config.quiet = True

E, NU, RHO = 10e9, 0.25, 2500.0


# ------------------------------------------------------------------------------ helpers

def _boundary(model, mask):
    """(boundary node ids, (edge start ids, edge end ids)) of the nodes in `mask` (CCW edges)."""
    h = model.layout
    fe, tn = h.free_edges, h.tri_nodes
    a, b = tn[fe[:, 0], fe[:, 1]], tn[fe[:, 0], (fe[:, 1] + 1) % 3]
    keep = mask[a]
    return np.unique(np.concatenate([a[keep], b[keep]])), (a[keep], b[keep])


def _depth_in_polygon(x, nodes, edges):
    """Largest depth [m] of `nodes` inside the convex polygon of CCW `edges` (< 0: all outside).

    For a convex polygon the depth of an inside point is its smallest distance to the
    edge lines (inward positive); the discs stay convex to within their tiny strains.
    """
    a, b = x[edges[0]], x[edges[1]]
    d = b - a
    n_out = np.stack([d[:, 1], -d[:, 0]], 1) / np.linalg.norm(d, axis=1)[:, None]
    inward = -((x[nodes][:, None, :] - a[None]) * n_out[None]).sum(-1)
    return float(inward.min(1).max())


def _rigid_body_split(x, v, m, mask):
    """(translational, rotational) kinetic energy [J/m] of the nodes in `mask` as a rigid body."""
    M = m[mask].sum()
    c = (m[mask, None] * x[mask]).sum(0) / M
    vc = (m[mask, None] * v[mask]).sum(0) / M
    r, w = x[mask] - c, v[mask] - vc
    inertia = (m[mask] * (r ** 2).sum(1)).sum()
    L = (m[mask] * (r[:, 0] * w[:, 1] - r[:, 1] * w[:, 0])).sum()
    return 0.5 * M * (vc ** 2).sum(), 0.5 * L * L / inertia


# -------------------------------------------------------------- 1. elastic disc impact

D, H_DISC, V_DISC, GAP = 0.010, 0.002, 1.0, 2e-5


def _disc_pair(device):
    """Disc A (gmsh, seeded) and its mirror image B about x = 0, tips on the x-axis GAP apart.

    The mirror symmetry makes the impact exactly head-on: the first contact is between the
    boundary vertex of A at angle 0 and that of B at angle pi.
    """
    R = 0.5 * D
    a = mesh.disc(D, H_DISC, seed=1, center=(-R - 0.5 * GAP, 0.0))
    p = a.points.copy()
    p[:, 0] *= -1.0
    b = TriMesh(p, a.triangles[:, ::-1].copy())  # reflection reverses the orientation
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, fracture_friction_deg=0.0)
    bld = wf.ModelBuilder()
    mid = bld.add_material(mat)
    ia = bld.add_body(a, mid, breakable=False)
    bld.add_body(b, mid, breakable=False)
    model = bld.finalize(device, "float64")
    A = model.layout.origin[:, 0] == ia
    return model, A, ~A, mat


def _rigid_penalty_depth(model, A, B, energy):
    """Interpenetration bound of the penalty: the depth at which the discs, moving as rigid bodies,
    have stored `energy` [J/m] in the contact.

    The approach s (beyond touching) is imposed as rigid displacements, the contact force
    F(s) on A comes from the solver's own contact kernel (p_n, distributed potential), and
    W(s) = integral_0^s F ds' is the work of the penalty. W(s*) = energy gives s*; the bound
    is the node depth of the rigid configuration at s*. Elastic bodies reach less: part of
    the energy goes into strain, and the tips flatten, which raises the contact force per
    depth. (For this tip-to-tip geometry W ~ p_n s^3 tan(a) sin(a) / h_alt, corners of
    half-angle a = 79 deg, h_alt ~ 1.7 mm: s* ~ 9e-6 m; the numerical s* is 1.03e-5 m. The
    naive flat-contact estimate sqrt(m v^2 / p_n) = 1.4e-6 m applies to an overlap spread
    over an element length and is not a bound for corners.)
    """
    sol = wf.Solver(model, contact=True)
    st = model.state()
    a_nodes, a_edges = _boundary(model, A)
    b_nodes, b_edges = _boundary(model, B)
    s_grid = np.linspace(0.0, 4e-5, 401)
    F, depth = [], []
    for s in s_grid:
        u = np.zeros((model.n_nodes, 2))
        u[A, 0] = 0.5 * (GAP + s)
        u[B, 0] = -0.5 * (GAP + s)
        st.set_displacement(u)
        sol.contact._redetect(st)
        st.f_contact.zero_()
        sol.contact.launch(st, sol.dt)
        F.append(-st.f_contact.numpy()[A, 0].sum())
        x = st.positions()
        depth.append(max(_depth_in_polygon(x, a_nodes, b_edges), _depth_in_polygon(x, b_nodes, a_edges)))
    F = np.array(F)
    W = np.concatenate([[0.0], np.cumsum(0.5 * (F[1:] + F[:-1]) * np.diff(s_grid))])
    assert W[-1] > energy, "extend the approach grid"
    assert np.all(F >= -1e-9 * F.max()), "the rigid-approach contact force must be repulsive"
    s_star = float(np.interp(energy, W, s_grid))
    return float(np.interp(s_star, s_grid, depth)), s_star


def test_head_on_disc_impact(device):
    """Two elastic discs (D = 10 mm, h = 2 mm, E = 10 GPa, p_n = 10 E, no damping) meet at +-1 m/s.

    References and tolerances:
    - momentum: sum m v is unchanged, |dP| / sum m |v| < 1e-6 (contact forces are equal and
      opposite by construction; measured 1e-16);
    - kinetic energy after separation: KE >= 0.98 KE0 at every sample (every 100 steps over
      0.3 ms, many vibration periods, after the 24 us contact ended; measured 0.987 - 0.999
      KE0, mean 0.992); the rest is elastic vibration of the discs (measured: 1.56 % of KE0
      is vibration, kinetic + strain, i.e. the rigid-body motion keeps 98.44 %; restitution
      v_after/v_before = 0.992); KE + strain energy = KE0 to 1e-3 (measured 7e-6: the
      penalty gives back what it took, contact work +1e-5 KE0);
    - interpenetration: the largest depth of a node of one disc inside the other disc's
      (deformed) boundary polygon stays below the rigid-body penalty estimate d*
      (`_rigid_penalty_depth`, d* = 1.0e-5 m) and above d*/3 (the penalty is not stiffer than
      p_n says). Measured 7.3e-6 m = 0.72 d*. For information the test also measures the depth
      of the nodes inside the other disc's circle of radius R about its current centroid
      (includes the elastic flattening of the other disc; measured 1.2e-5 m).
    """
    model, A, B, mat = _disc_pair(device)
    m = model.layout.mass
    st = model.state()
    v0 = np.zeros((model.n_nodes, 2))
    v0[A, 0], v0[B, 0] = V_DISC, -V_DISC
    st.set_velocity(v0)
    sol = wf.Solver(model, contact=True)
    ke0 = 0.5 * float((m * (v0 ** 2).sum(1)).sum())
    P0 = (m[:, None] * v0).sum(0)
    a_nodes, a_edges = _boundary(model, A)
    b_nodes, b_edges = _boundary(model, B)
    R = 0.5 * D

    # step by step through the impact: depth every step
    depth_max, circle_max, touched, n = -np.inf, -np.inf, None, 0
    while n < 5000:
        sol.step(st, 1)
        n += 1
        x = st.positions()
        d = max(_depth_in_polygon(x, a_nodes, b_edges), _depth_in_polygon(x, b_nodes, a_edges))
        depth_max = max(depth_max, d)
        cA = (m[A, None] * x[A]).sum(0) / m[A].sum()
        cB = (m[B, None] * x[B]).sum(0) / m[B].sum()
        circle_max = max(circle_max, R - np.linalg.norm(x[a_nodes] - cB, axis=1).min(),
                         R - np.linalg.norm(x[b_nodes] - cA, axis=1).min())
        if d > 0 and touched is None:
            touched = n
        if touched is not None and d < -1e-7:  # separated by more than 0.1 um
            break
    assert touched is not None and n < 5000, "the discs must meet and separate"
    sol.check(st)

    # after separation: sample several vibration periods (P-wave transit D/c ~ 4.6 us)
    sol.step(st, 100)
    cw_sep = sol.energies(st)["contact_work"]
    ke, vib, mech, restitution = [], [], [], []
    for _ in range(40):
        sol.step(st, 100)
        e = sol.energies(st)
        x, v = st.positions(), st.v.numpy()
        rigid = sum(_rigid_body_split(x, v, m, mask)[k] for mask in (A, B) for k in (0, 1))
        ke.append(e["kinetic"] / ke0)
        vib.append(1.0 - rigid / ke0)
        mech.append((e["kinetic"] + e["elastic"]) / ke0)
        restitution.append(-(m[A, None] * v[A]).sum(0)[0] / m[A].sum() / V_DISC)
        assert e["contact_work"] == pytest.approx(cw_sep, abs=1e-12 * ke0), "the discs touched again"
    sol.check(st)
    ke, vib, mech = np.array(ke), np.array(vib), np.array(mech)

    P1 = (m[:, None] * st.v.numpy()).sum(0)
    dP = np.abs(P1 - P0).max() / float((m * np.abs(v0[:, 0])).sum())
    assert dP < 1e-6, f"momentum changed by {dP:.2e} of sum m|v|"

    assert ke.min() >= 0.98, f"KE after separation down to {ke.min():.4f} KE0 (mean {ke.mean():.4f})"
    assert np.abs(mech - 1.0).max() < 1e-3, f"KE + strain energy off KE0 by {np.abs(mech - 1).max():.2e}"
    assert vib.max() < 0.02, f"vibration energy {vib.max():.4f} KE0"
    assert min(restitution) > 0.98, f"restitution {min(restitution):.4f}"

    d_star, s_star = _rigid_penalty_depth(model, A, B, ke0)
    assert depth_max <= d_star, f"max depth {depth_max:.3e} m exceeds the penalty estimate {d_star:.3e} m"
    assert depth_max >= d_star / 3, f"max depth {depth_max:.3e} m far below the penalty estimate {d_star:.3e} m"
    assert 0 < circle_max < 0.5 * H_DISC


# ------------------------------------------------------ 2. shattering block on a wall

V_BLOCK = 30.0
N_STEPS = 10_000
WEAK = dict(tensile_strength=1e5, cohesion=2e5, mode1_energy=0.1, mode2_energy=0.5)


def _block_on_wall(device, friction_deg):
    """10 x 10 mm breakable block (h = 2 mm, 78 triangles, 106 weak joints) 0.1 mm from a rigid wall."""
    blk = mesh.rectangle(0.01, 0.01, 0.002, seed=3, origin=(-0.0101, -0.005))
    wall = mesh.rectangle(0.004, 0.03, 0.002, seed=4, origin=(0.0, -0.015))
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, fracture_friction_deg=friction_deg, **WEAK)
    b = wf.ModelBuilder()
    mid = b.add_material(mat)
    b.add_body(blk, mid, breakable=True)
    b.add_body(wall, mid, rigid=True, velocity=(0.0, 0.0))
    model = b.finalize(device, "float64")
    st = model.state()
    v = np.zeros((model.n_nodes, 2))
    v[: 3 * model.n_split, 0] = V_BLOCK
    st.set_velocity(v)
    return model, st


# Bug B (joint -> contact stiffness jump): a joint that breaks while compressed (Mode II
# under compression) hands its overlap o from the joint penalty (force p_f o per edge) to
# the joint-face contact, whose force for the same overlap is 2 roles x 3 p_n (L / h_alt) o,
# 7-12 x stiffer at p_n = p_f (12 x for a right triangle's hypotenuse: 1.2e5 vs 1.0e4 N/m at
# o = 1e-7 m). The joint's 1/2 p_f o^2 is booked as fracture work and the contact gives back
# several times more: energy is created. Friction (case "default", phi_f = 30 deg) absorbs
# it; without friction KE rises to 1.07 KE0 here (1.9 KE0 at 3 m/s), contact work -0.11 KE0.
# It does not converge away with the time step (same at safety 0.025).
# Partly fixed: the joint-face contact now takes p_n matched to the joint's compressive
# penalty (contact.joint_face_constants), which brings the frictionless case from 1.075 to
# 1.038 KE0. Most of the rest came from couples of vertex-only neighbours (triangles that
# share a mesh vertex but no edge): their two corners, hinged at the vertex, overlap when the
# last joint there breaks, and pushing that overlap apart gave back energy the couple never
# stored. Since 2026-12-12 such a couple is skipped while either corner keeps an intact
# joint and then waits, unarmed, until it first stops touching (contact_forces.arm_state):
# max KE is now KE0 here (was 1.040) and studies/stability's shatter and sliver cases create
# no energy. Still open: the contact ends holding -1.3 % KE0 (limit -1 %), the same as with
# vertex-only couples left out altogether, so it comes from the joint faces.
CASES = {
    "default": dict(friction_deg=30.0),
    "frictionless": dict(friction_deg=0.0),
}
XFAIL = {
    "frictionless": pytest.mark.xfail(strict=True, raises=AssertionError,
                                      reason="bug B: energy created when compressed joints break into contact"),
}


@pytest.mark.parametrize("case", [pytest.param(k, marks=XFAIL.get(k, ())) for k in CASES])
def test_shattering_block_stays_stable(device, case):
    """Weak-jointed block at 30 m/s into a rigid wall, 10^4 steps at the automatic step.

    References and tolerances (kinetic energy sampled every 100 steps):
    - no BlowUpError (Solver.run checks every 100 steps), all positions finite;
    - at least 90 % of the joints break (the scene's premise; measured 100 %);
    - KE <= 1.01 (KE0 + W_ext) at every sample (W_ext = 0: the wall does not move);
      "default" measured max KE = KE0 (the initial value), final 0.32 KE0 (friction took 0.63,
      fracture 0.02, strain energy 0.01);
    - the energy stored in contact, contact_work - friction, ends >= -1 % of KE0 (a negative
      value is energy created by contact forces, which the balance cannot see: contact_work
      enters it with its sign). Checked where friction does not mask it ("frictionless");
    - energy balance error < 1e-3 (measured 2e-5 .. 5e-5).
    Case "frictionless" is bug B (see above): KE now stays <= KE0 (1.038 before the vertex-only
    couples were armed late, 1.075 before the matched face penalty) but the contact ends at -1.3 % KE0.
    """
    cfg = CASES[case]
    model, st = _block_on_wall(device, cfg["friction_deg"])
    sol = wf.Solver(model, contact=True)
    m = model.layout.mass
    ke0 = 0.5 * float((m * (st.v.numpy() ** 2).sum(1)).sum())
    worst = []

    def sample(s):
        e = sol.energies(s)
        worst.append(e["kinetic"] / (ke0 + max(e["external_work"], 0.0)))

    sol.run(st, N_STEPS, interval=100, callback=sample)
    e = sol.energies(st)
    x = st.positions()
    broken = float((st.joint_state.numpy()[: model.n_joints] != 0).mean())
    assert np.isfinite(x).all() and np.isfinite(st.v.numpy()).all()
    assert broken >= 0.9, f"only {broken:.0%} of the joints broke"
    assert max(worst) <= 1.01, f"kinetic energy reached {max(worst):.4f} x (KE0 + W_ext)"
    if cfg["friction_deg"] == 0.0:
        stored = (e["contact_work"] - e["friction"]) / ke0
        assert stored >= -0.01, f"contact created {-stored:.3f} KE0"
    assert e["balance_error"] < 1e-3, f"balance error {e['balance_error']:.2e}"


# ------------------------------------------------------ 3. block sliding to rest

PHI_F, V_SLIDE, G = 30.0, 0.01, 9.81


def test_friction_stops_sliding_block(device):
    """Continuous block (10 x 10 mm, E = 1 GPa) on a rigid platen, gravity 9.81 m/s^2, v0 = 0.01 m/s.

    References and tolerances:
    - deceleration: least-squares slope of the block's mean (centre-of-mass) velocity between
      0.9 v0 and 0.1 v0 equals -g tan(phi_f) = -5.664 m/s^2 within 2 % (measured -0.02 %);
    - energy: once stopped (KE < 1e-4 KE0 at 1.3 x the stopping time v0 / (g tan phi_f)),
      the friction dissipation equals KE0 within 2 % (measured 0.9991 KE0; 0.09 % went to
      the element damping) and never decreased.
    The block has light element damping (beta = 0.1): undamped, the onset of friction sets the
    block vibrating with an amplitude far above its static penetration m g / k_contact (~1e-11
    m), the block chatters on the stiff penalty, and the slope comes out 3 % low (measured
    -2.96 %, dissipation 0.94 KE0 at 1.3 t_stop with the block still moving).
    """
    blk = mesh.rectangle(0.01, 0.01, 0.002, seed=5, origin=(-0.005, 0.0))
    plat = mesh.rectangle(0.03, 0.004, 0.002, seed=6, origin=(-0.015, -0.004))
    mat = wf.Material(youngs_modulus=1e9, poisson_ratio=NU, density=RHO, fracture_friction_deg=PHI_F, damping=0.1)
    b = wf.ModelBuilder(gravity=(0.0, -G))
    mid = b.add_material(mat)
    ib = b.add_body(blk, mid, breakable=False)
    b.add_body(plat, mid, rigid=True, velocity=(0.0, 0.0))
    model = b.finalize(device, "float64")
    B = model.layout.origin[:, 0] == ib
    m = model.layout.mass
    M = m[B].sum()
    st = model.state()
    v = np.zeros((model.n_nodes, 2))
    v[B, 0] = V_SLIDE
    st.set_velocity(v)
    sol = wf.Solver(model, contact=True)
    ke0 = 0.5 * M * V_SLIDE ** 2
    a_ref = G * np.tan(np.radians(PHI_F))
    n_total = int(1.3 * V_SLIDE / a_ref / sol.dt)
    chunk = 25
    t, vx, fric = [], [], []
    for _ in range(n_total // chunk):
        sol.step(st, chunk)
        t.append(st.time)
        vx.append(float((m[B] * st.v.numpy()[B, 0]).sum() / M))
        fric.append(sol.contact.friction_dissipation())
    sol.check(st)
    t, vx, fric = np.array(t), np.array(vx), np.array(fric)
    sel = (vx < 0.9 * V_SLIDE) & (vx > 0.1 * V_SLIDE)
    assert sel.sum() > 100
    slope = np.polyfit(t[sel], vx[sel], 1)[0]
    assert slope == pytest.approx(-a_ref, rel=0.02), f"deceleration {-slope:.4f} vs g tan(phi_f) = {a_ref:.4f}"
    e = sol.energies(st)
    assert e["kinetic"] < 1e-4 * ke0, f"not stopped: KE = {e['kinetic'] / ke0:.2e} KE0"
    assert np.all(np.diff(fric) >= 0) and fric[0] >= 0
    assert e["friction"] == pytest.approx(ke0, rel=0.02), f"friction dissipated {e['friction'] / ke0:.4f} KE0"


# ------------------------------------------- 4. fast approach against the Verlet buffer

def _tip_to_tip(device, speed, gap=0.5e-3):
    """Two single-triangle elastic bodies (equilateral, circumradius 1 mm), tips on the x-axis `gap` apart."""
    r = 1e-3
    ang = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    T = r * np.stack([np.cos(ang), np.sin(ang)], 1)  # vertex 0 points to +x
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, fracture_friction_deg=0.0)
    b = wf.ModelBuilder()
    mid = b.add_material(mat)
    ia = b.add_body(TriMesh(T + [-r - 0.5 * gap, 0.0], [[0, 1, 2]]), mid, breakable=False)
    b.add_body(TriMesh(-T + [r + 0.5 * gap, 0.0], [[0, 1, 2]]), mid, breakable=False)  # tip to -x
    model = b.finalize(device, "float64")
    A = model.layout.origin[:, 0] == ia
    st = model.state()
    v = np.zeros((model.n_nodes, 2))
    v[A, 0], v[~A, 0] = speed, -speed
    st.set_velocity(v)
    return model, st


# Formerly bug A: couples were re-detected only between chunks of graph_steps (50) steps,
# so a node faster than buffer / (2 graph_steps dt) could cross the Verlet buffer inside a
# chunk: at +-100 m/s the tips overlapped 0.12 mm unseen and were thrown apart with 1.77 KE0.
# Solver.step now sizes each chunk from the largest speed (Contact.plan_chunk).
@pytest.mark.parametrize("speed", [30.0, 100.0])
def test_fast_approach_gains_no_energy(device, speed):
    """Tip-to-tip impact at +-speed (no friction, no damping): after separation KE <= 1.01 KE0 and
    the contact work >= -0.01 KE0 (the penalty cannot give back more than it took).

    30 m/s (nodes move < buffer/2 per chunk): measured KE 0.96 KE0, contact work +1e-3 KE0.
    """
    model, st = _tip_to_tip(device, speed)
    m = model.layout.mass
    ke0 = 0.5 * float((m * (st.v.numpy() ** 2).sum(1)).sum())
    # graphs on (CPU graphs replay too): the chunks the speed check shortens replay
    # power-of-two graphs (Solver.step), which must see the same physics
    sol = wf.Solver(model, contact=True, use_graphs=True)
    sol.run(st, 5000, interval=50)
    assert sol.counters["short_chunks"] > 0, "the speed check should have shortened chunks"
    A = model.layout.origin[:, 0] == 0
    x = st.positions()
    assert x[~A, 0].min() - x[A, 0].max() > 1e-3, "the triangles must have separated"
    e = sol.energies(st)
    assert e["kinetic"] <= 1.01 * ke0, f"KE after separation {e['kinetic'] / ke0:.4f} KE0"
    assert e["contact_work"] >= -0.01 * ke0, f"contact work {e['contact_work'] / ke0:.4f} KE0"
