"""Single cohesive joint against the analytical law of spec section 4.

Set-up shared by the driven tests: two triangles of one breakable body share the
vertical edge x = 0, 0 <= y <= L (L = 1 mm, so the joint length is h = L). Triangle A
(apex at (-L, L/2)) is on the left, B (apex at (+L, L/2)) on the right, so the joint
normal n = (-1, 0) points into A and the tangent is t = (0, 1): moving A along n opens
the joint, along t slides it.

The joint is driven kinematically: every node of A gets a prescribed velocity (rigid
translation, started by a smooth cosine ramp of RAMP_STEPS steps), every node of B is
fixed. Both triangles stay unstrained (no CST forces), the opening and slip are uniform
along the joint (the three Simpson points agree) and the only force on A's nodes
besides the reaction is the joint force. The integrator gives the reaction of a
prescribed node as r = m (v^{n+1/2} - v^{n-1/2}) / dt - f^n, so the joint force on A in
step n is F = sum_A [m dv/dt - r]; the inertial term is non-zero only during the ramp.
The force of step n is evaluated at the displacement u^n at the start of the step, so
each sample pairs F with the opening/slip read from u before that step. Tractions are
sigma = -F.n / h, tau = -F.t / h (the joint pulls A back).

Peaks are resolved by sampling every step: the pre-peak branch 2x - x^2 and the
softening curve (z'(0) = 0) are both flat at the peak, so with >= 40 steps across the
elastic limit o_p (s_p) the largest sample is within ~(1/80)^2 ~ 2e-4 of the peak.

Material (rock-like, explained where the numbers matter): E = 20 GPa, nu = 0.25,
rho = 2700 kg/m^3, f_t = 5 MPa, c = 15 MPa, phi_i = 30 deg, G_I = 20 J/m^2,
G_II = 100 J/m^2 (5 G_I). The fracture penalty is p_f = 2 E = 40 GPa rather than the
default 10 E so that the elastic limit o_p = 2 h f_t / p_f = 0.25 um is not negligible
against the softening length o_t = G_I / (0.386307 f_t) = 10.35 um: the pre-peak energy
(2/3 f_t o_p = 0.83 J/m^2, 4 % of G_I) is then really tested, and the peak is resolved
by ~47 steps across o_p (with 10 E, o_p = 50 nm would be only ~10 steps).

All runs are float64 and take ~2000 steps of the automatic time step (the joint is
moved through o_p + o_t, resp. s_p + s_t, in TARGET_STEPS steps).
"""
import math

import numpy as np
import pytest
import warp as wp
from scipy.integrate import quad, simpson
from scipy.optimize import brentq

from warpfdem import Material, ModelBuilder, Solver, TriMesh
from warpfdem.kernels import kernels_for
from warpfdem.kernels.joints import JOINT_INTACT, JOINT_MIXED, JOINT_MODE_I, JOINT_MODE_II, joint_row
from warpfdem.materials import SOFTENING_AREA

L = 1e-3  # joint length h [m]
TARGET_STEPS = 2000  # steps to move through the whole softening law
RAMP_STEPS = 50  # smooth start of the prescribed velocity [steps]

ROCK = dict(
    density=2700.0,
    youngs_modulus=20e9,
    poisson_ratio=0.25,
    tensile_strength=5e6,
    cohesion=15e6,
    internal_friction_deg=30.0,
    mode1_energy=20.0,
    mode2_energy=100.0,
    fracture_penalty=40e9,
)

N_JOINT = np.array([-1.0, 0.0])  # joint normal (into A)
T_JOINT = np.array([0.0, 1.0])  # joint tangent


# --------------------------------------------------------------------------- reference law
# An independent numpy transcription of spec section 4 (not of kernels/joints.py).

EM_A, EM_B, EM_C = 0.63, 1.8, 6.0


def z_ref(D):
    """Evans-Marathe softening z(D), spec section 4."""
    D = np.clip(np.asarray(D, dtype=np.float64), 0.0, 1.0)
    ab = EM_A + EM_B
    return (1.0 - (ab - 1.0) / ab * np.exp(D * (EM_A + EM_C * EM_B) / (ab * (1.0 - ab)))) * (
        EM_A * (1.0 - D) + EM_B * (1.0 - D) ** EM_C)


def limits(mat, h=L, sigma_n=0.0, k=SOFTENING_AREA):
    """(o_p, o_t, f_s, s_p, s_t) of the law; sigma_n >= 0 is a normal compression [Pa]."""
    ft, pf = mat.tensile_strength, mat.joint_penalty
    fs = mat.cohesion + sigma_n * math.tan(math.radians(mat.internal_friction_deg))
    return 2 * h * ft / pf, mat.mode1_energy / (k * ft), fs, 2 * h * fs / pf, mat.mode2_energy / (k * fs)


def rock(**kw):
    return Material(**{**ROCK, **kw})


# --------------------------------------------------------------------------- the rig


def two_triangles():
    pts = np.array([[-L, 0.5 * L], [0.0, 0.0], [0.0, L], [L, 0.5 * L]])
    return TriMesh(pts, np.array([[0, 1, 2], [1, 3, 2]]))


def in_A(X):
    """Mask of the split nodes of triangle A (node 3t + k belongs to triangle t)."""
    c = np.asarray(X).reshape(-1, 3, 2).mean(axis=1)
    return np.repeat(c[:, 0] < 0.0, 3)


def in_B(X):
    return ~in_A(X)


def build(device, mat, velocity=None, dt=None):
    """Two-triangle model: A driven at `velocity` [m/s] after a ramp (None: A fixed), B fixed."""
    b = ModelBuilder(plane="strain")
    b.add_material(mat)
    b.add_body(two_triangles())
    if velocity is None:
        b.fix(in_A)
    else:
        prog = b.add_program(0.0, RAMP_STEPS * dt)
        b.prescribe_velocity(in_A, tuple(velocity), "xy", program=prog)
    b.fix(in_B)
    model = b.finalize(device, "float64")
    assert model.n_joints == 1
    solver = Solver(model)
    return model, solver


def auto_dt(device, mat):
    """The automatic time step of the rig (it does not depend on the boundary conditions)."""
    return build(device, mat)[1].dt


class Rig:
    """Steps a single-joint model one step at a time and records the joint history."""

    def __init__(self, model, solver, state=None):
        self.model, self.solver = model, solver
        self.state = state if state is not None else model.state()
        self.A = np.nonzero(in_A(model.layout.X))[0]
        self.mA = model.layout.mass[self.A]
        jn = model.layout.joint_nodes[0]
        self.iA, self.iB = jn[0], jn[3]  # a coincident pair (end 1)
        X = model.layout.X
        e = X[jn[1]] - X[jn[0]]
        self.h = float(np.linalg.norm(e))
        assert np.allclose(e / self.h, T_JOINT) and np.allclose(self.h, L)
        self.rows = []

    def jump(self, u):
        d = u[self.iA] - u[self.iB]
        return float(d @ N_JOINT), float(d @ T_JOINT)

    def step(self):
        """One step; returns (opening, slip, sigma, tau, damage (3,), joint_state, mode_ratio)."""
        st = self.state
        u0 = st.u.numpy().astype(np.float64)
        v0 = st.v.numpy().astype(np.float64)
        self.solver.step(st, 1)
        v1 = st.v.numpy().astype(np.float64)
        r = st.reaction.numpy().astype(np.float64)
        F = (self.mA[:, None] * (v1[self.A] - v0[self.A]) / self.solver.dt - r[self.A]).sum(axis=0)
        o, s = self.jump(u0)
        row = (o, s, -float(F @ N_JOINT) / self.h, -float(F @ T_JOINT) / self.h,
               st.damage.numpy()[0].astype(np.float64).copy(), int(st.joint_state.numpy()[0]),
               float(st.mode_ratio.numpy()[0]))
        self.rows.append(row)
        return row

    def run_until_broken(self, max_steps):
        for _ in range(max_steps):
            if self.step()[5] != JOINT_INTACT:
                return
        raise AssertionError(f"the joint did not break within {max_steps} steps")

    def history(self):
        o, s, sg, ta, D, js, mr = zip(*self.rows)
        return dict(o=np.array(o), s=np.array(s), sigma=np.array(sg), tau=np.array(ta),
                    D=np.array(D), state=np.array(js), ratio=np.array(mr))

    def absorbed_work(self):
        """Work done on A by its reactions, less A's kinetic energy: the work put into the joint [J/m]."""
        e = self.solver.energies(self.state)
        return e["external_work"] - e["kinetic"], e


def driven(device, mat, direction, distance):
    """A rig moving A along unit `direction` (x, y) through `distance` [m] in ~TARGET_STEPS steps."""
    dt = auto_dt(device, mat)
    speed = distance / (TARGET_STEPS * dt)
    model, solver = build(device, mat, velocity=speed * np.asarray(direction, float), dt=dt)
    assert solver.dt == dt
    return Rig(model, solver), speed * dt


# --------------------------------------------------------------------------- softening curve

_J64 = kernels_for(wp.float64).joints
softening64 = _J64.softening


@wp.kernel
def _eval_softening(D: wp.array(dtype=wp.float64), z: wp.array(dtype=wp.float64)):
    i = wp.tid()
    z[i] = softening64(D[i])


def warp_softening(device, D):
    with wp.ScopedDevice(device):
        d = wp.array(np.asarray(D, np.float64), dtype=wp.float64)
        z = wp.zeros(len(D), dtype=wp.float64)
        wp.launch(_eval_softening, len(D), inputs=[d, z])
    return z.numpy()


def test_softening_curve(device):
    """z(D) of the kernel: z(0) = 1, z(1) = 0, area 0.386307 within 1e-5.

    The Warp `softening` function is evaluated on 20001 points of [0, 1] and integrated
    with Simpson's rule (error ~1e-15 for this smooth curve); the area is compared with
    SOFTENING_AREA = 0.386307 (tolerance 1e-5) and with scipy.integrate.quad of the
    independent numpy transcription z_ref (tolerance 1e-9). The curve must also match
    z_ref pointwise (1e-12), decrease monotonically and be clamped outside [0, 1].
    """
    D = np.linspace(0.0, 1.0, 20001)
    z = warp_softening(device, D)
    area = simpson(z, x=D)
    area_ref, _ = quad(z_ref, 0.0, 1.0, epsabs=1e-14, epsrel=1e-14)
    assert abs(area - SOFTENING_AREA) < 1e-5, area
    assert abs(area - area_ref) < 1e-9, (area, area_ref)
    assert abs(z[0] - 1.0) < 1e-12 and abs(z[-1]) < 1e-12, (z[0], z[-1])
    assert np.max(np.abs(z - z_ref(D))) < 1e-12
    assert np.all(np.diff(z) <= 1e-15)
    zc = warp_softening(device, np.array([-0.5, 1.5]))
    assert abs(zc[0] - 1.0) < 1e-12 and abs(zc[1]) < 1e-12


# --------------------------------------------------------------------------- h^2 form of the law

V5 = wp.types.vector(5, wp.float64)
_direct64 = _J64.point_traction
_scaled64 = _J64.scaled_point_traction
_lengths64 = _J64.length_constants


@wp.kernel
def _eval_point_forms(o: wp.array(dtype=wp.float64), s: wp.array(dtype=wp.float64), D: wp.array(dtype=wp.float64),
                      h: wp.array(dtype=wp.float64), props: wp.array(dtype=joint_row(wp.float64)),
                      direct: wp.array(dtype=V5), scaled: wp.array(dtype=V5)):
    i = wp.tid()
    c = props[0]
    hi = h[i]
    kn, op, inv_op, sp_fs = _lengths64(hi, wp.float64(1.0) / hi, c)
    sg, ta, Dm, a, b = _direct64(o[i], s[i], D[i], c, kn, op, inv_op, sp_fs)
    direct[i] = V5(sg, ta, Dm, a, b)
    q = hi * hi
    sg, ta, Dm, a, b = _scaled64(o[i] * hi, s[i] * hi, D[i], c, q, wp.float64(1.0) / q)
    scaled[i] = V5(sg, ta, Dm, a, b)


def test_scaled_law_matches_direct_law(device):
    """joint_forces evaluates the law from o h, s h and h^2 (no sqrt before the peak).

    On 8 000 states (o from -2 o_p to 3 o_p + o_t, s from -3 s_p to 3 s_p, previous damage
    0, 0.3 or 0.9, h 0.4 mm or 37 mm) the h^2 form gives the tractions of the direct form
    (point_traction, which the driven tests check against the spec) within 1e-12 of f_t,
    and the same damage; both branches of the h^2 form (pre-peak without h, the rest
    through point_traction) are exercised.
    """
    mat = rock()
    model, _ = build(device, mat)
    rng = np.random.default_rng(7)
    n = 8000
    h = rng.choice([0.4e-3, 37e-3], n)
    o_p, o_t, fs, s_p, _ = limits(mat, h=h)
    o = rng.uniform(-2.0, 3.0, n) * o_p + rng.uniform(0.0, 1.0, n) * (rng.uniform(size=n) < 0.3) * o_t
    s = rng.uniform(-3.0, 3.0, n) * s_p
    D = rng.choice([0.0, 0.3, 0.9], n, p=[0.6, 0.2, 0.2])
    with wp.ScopedDevice(device):
        arrays = [wp.array(x, dtype=wp.float64) for x in (o, s, D, h)]
        direct, scaled = wp.zeros(n, dtype=V5), wp.zeros(n, dtype=V5)
        wp.launch(_eval_point_forms, n, inputs=[*arrays, model.joint_props, direct, scaled])
    direct, scaled = direct.numpy(), scaled.numpy()
    ft = mat.tensile_strength
    assert np.max(np.abs(scaled[:, :2] - direct[:, :2])) < 1e-12 * ft
    assert np.max(np.abs(scaled[:, 2:] - direct[:, 2:])) < 1e-12
    # the pre-peak branch (never damaged, o <= o_p and |s| <= s_p with s_p from the current
    # compression) against the rest: both occur
    fs_now = mat.cohesion + np.maximum(-o, 0.0) * mat.joint_penalty / h * math.tan(math.radians(mat.internal_friction_deg))
    pre_peak = (D == 0.0) & (o <= o_p) & (np.abs(s) <= 2.0 * h * fs_now / mat.joint_penalty)
    assert 0.1 < pre_peak.mean() < 0.9, pre_peak.mean()
    assert np.all(direct[pre_peak, 2] == 0.0) and np.all(direct[~pre_peak & (D > 0.0), 2] > 0.0)


# --------------------------------------------------------------------------- the CPU's chunked kernel


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_chunked_joint_kernel_matches_per_joint_kernel(precision):
    """joint_forces_chunked (the CPU form: SIMD over chunks of 128 joints) gives the results
    of joint_forces (one thread per joint, the CUDA form) bit for bit on the CPU (on CUDA
    the compiler contracts the two kernels' multiply-adds differently; it runs joint_forces).

    A 30 x 20 breakable block (1 750 joints: 13 full chunks and a partial one) with random
    nodal displacements of up to 0.5 o_p, 4 o_p or 1.5 o_t, so that its joints are opened, closed,
    slid, compressed, past the peak and broken by the step; 30 % carry earlier damage and
    10 % are already broken (their forces must stay as they were). Forces, damage, joint
    states, mode ratios and the broke flag must be identical, and each kind of joint must
    occur (pre-peak at all three points, the general path, newly broken), so that both
    branches of the chunked kernel are compared.
    """
    from warpfdem.mesh import structured_rectangle

    mat = rock()
    w = 30 * L
    b = ModelBuilder(plane="strain")
    b.add_body(structured_rectangle(w, 20 * L, 30, 20), b.add_material(mat), breakable=True)
    model = b.finalize("cpu", precision)
    solver = Solver(model)
    o_p, o_t, *_ = limits(mat)
    rng = np.random.default_rng(11)
    nj = model.n_joints
    dtype = np.float32 if precision == "float32" else np.float64
    u = rng.uniform(-1.0, 1.0, (model.n_nodes, 2)) * rng.choice([0.5 * o_p, 4.0 * o_p, 1.5 * o_t], (model.n_nodes, 1),
                                                                  p=[0.5, 0.35, 0.15])
    damage = rng.uniform(0.0, 0.95, (nj, 3)) * (rng.uniform(size=(nj, 1)) < 0.3)
    state0 = np.where(rng.uniform(size=nj) < 0.1, JOINT_MODE_I, JOINT_INTACT).astype(np.int32)
    force0 = rng.normal(size=(2 * nj, 2)).astype(dtype)

    results = []
    for kernel in ("joint_forces", "joint_forces_chunked"):
        st = model.state()
        st.set_displacement(u)
        st.damage.assign(damage.astype(dtype))
        st.joint_state.assign(state0)
        st.joint_force.assign(force0)
        solver._launch_joint_forces(st, chunked=(kernel == "joint_forces_chunked"))
        results.append({name: getattr(st, name).numpy().copy()
                        for name in ("joint_force", "damage", "joint_state", "mode_ratio", "joint_broke")})
    per_joint, chunked = results
    for name in per_joint:
        np.testing.assert_array_equal(chunked[name], per_joint[name], err_msg=name)
    intact0 = state0 == JOINT_INTACT
    new_broken = intact0 & (per_joint["joint_state"] != JOINT_INTACT)
    newly_damaged = intact0 & (per_joint["damage"].max(1) > damage.max(1))
    untouched = intact0 & (per_joint["damage"].max(1) == 0.0)
    assert new_broken.sum() >= 10 and newly_damaged.sum() >= 10 and untouched.sum() >= 100, (
        new_broken.sum(), newly_damaged.sum(), untouched.sum())
    np.testing.assert_array_equal(per_joint["joint_force"].reshape(nj, 2, 2)[~intact0], force0.reshape(nj, 2, 2)[~intact0])


# --------------------------------------------------------------------------- Mode I


def mode_I_run(device, mat):
    o_p, o_t, *_ = limits(mat, k=mat.softening_factor)
    rig, d_step = driven(device, mat, N_JOINT, o_p + o_t)
    rig.run_until_broken(int(1.5 * TARGET_STEPS))
    return rig, rig.history(), o_p, o_t, d_step


def test_mode_I(device):
    """Pure opening: peak f_t (0.5 %), post-peak energy G_I (1 %), break at o_p + o_t.

    - Peak: the largest sampled normal traction (sampling every step, ~47 steps across
      o_p) equals f_t within 0.5 %, and occurs at o_p within two steps' opening.
    - The whole sampled curve follows the law (2x - x^2 before o_p, z(D) f_t after, with
      D = (o - o_p)/o_t) within 1e-9 f_t.
    - Energy: the work done on A until breakage is h (G_I + 2/3 f_t o_p): the pre-peak
      area under f_t (2x - x^2), x = o/o_p, is 2/3 f_t o_p, the post-peak area is
      f_t o_t * 0.386307 = G_I. The measured work minus h 2/3 f_t o_p must equal h G_I
      within 1 % (the left-Riemann quadrature of the step adds ~1e-4).
    - Breakage: the opening of the step in which the joint breaks is within one step's
      opening increment (0.05 % of o_p + o_t) above o_p + o_t; the tolerance is 0.1 %.
    - State Mode I (1), mode ratio 1 (all damage is Mode I).
    """
    mat = rock()
    rig, H, o_p, o_t, d_step = mode_I_run(device, mat)
    ft, h = mat.tensile_strength, L
    intact = H["state"] == JOINT_INTACT
    o, sigma = H["o"][intact], H["sigma"][intact]

    peak = sigma.max()
    assert abs(peak / ft - 1.0) < 5e-3, peak / ft
    assert abs(o[np.argmax(sigma)] - o_p) <= 2 * d_step

    x = o / o_p
    law = np.where(x <= 1.0, (2 * x - x * x) * ft, z_ref((o - o_p) / o_t) * ft)
    assert np.max(np.abs(sigma - law)) < 1e-9 * ft
    assert np.max(np.abs(H["tau"])) < 1e-9 * ft

    work, e = rig.absorbed_work()
    pre_peak = h * 2.0 / 3.0 * ft * o_p
    post_peak = work - pre_peak
    assert abs(post_peak / (h * mat.mode1_energy) - 1.0) < 1e-2, post_peak / (h * mat.mode1_energy)
    assert abs(e["joint_work"] - work) < 1e-6 * work  # the same work, seen from the joint side

    o_break = H["o"][-1]
    assert H["state"][-1] == JOINT_MODE_I
    assert abs(o_break / (o_p + o_t) - 1.0) < 1e-3, o_break / (o_p + o_t)
    assert o_break >= o_p + o_t - 1e-12 * o_t and o_break < o_p + o_t + d_step * (1 + 1e-9)
    assert H["ratio"][-1] == pytest.approx(1.0, abs=1e-12)
    assert np.all(H["D"][-1] >= 1.0)


def test_ygeo_convention(device):
    """Material(softening="ygeo") dissipates 1.159 G_I after the peak (1 %).

    Y-Geo uses o_t = 3 G_I / f_t; the energy after the peak is f_t o_t times the area
    0.386307 under z(D), i.e. 3 * 0.386307 G_I = 1.158921 G_I. The joint breaks at
    o_p + 3 G_I / f_t (0.1 %).
    """
    mat = rock(softening="ygeo")
    assert mat.softening_factor == pytest.approx(1.0 / 3.0)
    rig, H, o_p, o_t, d_step = mode_I_run(device, mat)
    assert o_t == pytest.approx(3.0 * mat.mode1_energy / mat.tensile_strength)
    work, _ = rig.absorbed_work()
    post_peak = work - L * 2.0 / 3.0 * mat.tensile_strength * o_p
    expected = 3.0 * SOFTENING_AREA * mat.mode1_energy * L
    assert abs(post_peak / expected - 1.0) < 1e-2, post_peak / expected
    assert abs(post_peak / (L * mat.mode1_energy) - 1.158921) < 1.159e-2
    assert H["state"][-1] == JOINT_MODE_I
    assert abs(H["o"][-1] / (o_p + o_t) - 1.0) < 1e-3


# --------------------------------------------------------------------------- Mode II


@pytest.mark.parametrize("sigma_n", [0.0, 10e6], ids=["sigma_n=0", "sigma_n=10MPa"])
def test_mode_II(device, sigma_n):
    """Shear under a normal compression sigma_n: peak c + sigma_n tan(phi_i), post-peak G_II.

    A is first pushed into B by o = -sigma_n h / p_f (initial displacement of A's nodes;
    the compressive penalty gives sigma = (p_f / h) o = -sigma_n, checked to 1e-9), then
    slid along t at constant velocity with its normal velocity held at 0.
    - Peak shear traction (every step sampled, 80-150 steps across s_p) = f_s =
      c + sigma_n tan(phi_i) within 1 %; sigma_n = 0 gives f_s = c.
    - Post-peak shear work: work on A until breakage minus the pre-peak area
      h 2/3 f_s s_p equals h G_II within 1 % (no work is done normal to the joint).
    - Breaks at s_p + s_t (0.1 %), state Mode II (2), mode ratio 0.
    """
    mat = rock()
    o_p, o_t, fs, s_p, s_t = limits(mat, sigma_n=sigma_n)
    dt = auto_dt(device, mat)
    speed = (s_p + s_t) / (TARGET_STEPS * dt)
    model, solver = build(device, mat, velocity=speed * T_JOINT, dt=dt)
    rig = Rig(model, solver)
    o0 = -sigma_n * L / mat.joint_penalty
    rig.state.set_displacement(o0 * N_JOINT, rig.A)
    rig.run_until_broken(int(1.5 * TARGET_STEPS))
    H = rig.history()
    intact = H["state"] == JOINT_INTACT

    assert np.allclose(H["o"], o0, rtol=0, atol=1e-15)
    assert np.max(np.abs(H["sigma"][intact] + sigma_n)) <= 1e-9 * mat.cohesion
    peak = H["tau"][intact].max()
    assert abs(peak / fs - 1.0) < 1e-2, peak / fs
    if sigma_n == 0.0:
        assert abs(peak / mat.cohesion - 1.0) < 1e-2

    work, _ = rig.absorbed_work()
    post_peak = work - L * 2.0 / 3.0 * fs * s_p
    assert abs(post_peak / (L * mat.mode2_energy) - 1.0) < 1e-2, post_peak / (L * mat.mode2_energy)

    assert H["state"][-1] == JOINT_MODE_II
    assert abs(H["s"][-1] / (s_p + s_t) - 1.0) < 1e-3, H["s"][-1] / (s_p + s_t)
    assert H["ratio"][-1] == pytest.approx(0.0, abs=1e-12)


# --------------------------------------------------------------------------- unloading


def test_irreversible_unload_reload(device):
    """Load past the peak to D = 0.3, unload to zero opening, reload: secant, no healing.

    Driven by imposed displacements (every node fixed, A's displacement set before each
    step), because the prescribed-velocity programmes cannot reverse: with v = 0 before
    and after a step the reaction is exactly minus the joint force at the imposed u, so
    this samples the law quasi-statically while state.damage carries the history.
    Path: 0 -> o_1 = o_p + 0.3 o_t (400 increments) -> 0 (200) -> o_p + 0.45 o_t (300).
    - Below o_1 on unloading and reloading the traction is on the secant
      sigma = z(D_max) f_t o / (o_p + D_max o_t), D_max = 0.3, within 1 % (relative).
    - Beyond o_1 on reloading it rejoins the envelope z(D) f_t (1 %).
    - The damage (all three points) never decreases, stays D_max while below o_1, and
      the joint stays intact.
    """
    mat = rock()
    o_p, o_t, *_ = limits(mat)
    ft = mat.tensile_strength
    model, solver = build(device, mat)
    rig = Rig(model, solver)
    D1 = 0.3
    o1 = o_p + D1 * o_t
    path = np.concatenate([np.linspace(0.0, o1, 401)[1:], np.linspace(o1, 0.0, 201)[1:],
                           np.linspace(0.0, o_p + 0.45 * o_t, 301)[1:]])
    phase = np.concatenate([np.zeros(400), np.ones(200), np.full(300, 2)])
    for o in path:
        rig.state.set_displacement(o * N_JOINT, rig.A)
        rig.step()
    H = rig.history()
    assert np.allclose(H["o"], path, rtol=0, atol=1e-18)
    assert np.all(H["state"] == JOINT_INTACT)
    D = H["D"]
    assert np.all(np.diff(D, axis=0) >= 0.0), "damage decreased"
    assert D[399] == pytest.approx([D1] * 3, rel=1e-9)

    slope = z_ref(D1) * ft / (o_p + D1 * o_t)
    below = (phase > 0) & (H["o"] < o1 * (1 - 1e-9)) & (H["o"] > 0)
    assert below.sum() > 300
    secant = slope * H["o"][below]
    assert np.max(np.abs(H["sigma"][below] / secant - 1.0)) < 1e-2
    assert np.allclose(D[below], D1, rtol=1e-12, atol=0)
    zero = (phase > 0) & (H["o"] == 0)
    assert np.all(np.abs(H["sigma"][zero]) < 1e-9 * ft)

    beyond = (phase == 2) & (H["o"] > o1 * (1 + 1e-9))
    assert beyond.sum() > 20
    env = z_ref((H["o"][beyond] - o_p) / o_t) * ft
    assert np.max(np.abs(H["sigma"][beyond] / env - 1.0)) < 1e-2
    assert D[-1] == pytest.approx([0.45] * 3, rel=1e-9)


# --------------------------------------------------------------------------- mixed mode


def mixed_break_point(o_p, o_t, s_p, s_t, direction):
    """Where a straight path (o, s) = w * direction, |direction| = 1, reaches D = 1."""
    dn, dt_ = direction

    def D(w):
        a = max((w * dn - o_p) / o_t, 0.0)
        b = max((w * dt_ - s_p) / s_t, 0.0)
        return math.hypot(a, b) - 1.0

    w = brentq(D, 0.0, 10 * (o_t + s_t), xtol=1e-18)
    a = (w * dn - o_p) / o_t
    b = (w * dt_ - s_p) / s_t
    return w, a, b


@pytest.mark.parametrize("case", ["45deg", "equal"])
def test_mixed_mode(device, case):
    """Opening and sliding together break the joint in mixed mode (state 3).

    The Mode I and Mode II damage components are a = (o - o_p)/o_t, b = (|s| - s_p)/s_t
    and D = sqrt(a^2 + b^2); the kernel records mode_ratio = a^2 / (a^2 + b^2) (the Mode I
    share of D^2) at breakage.
    - "45deg": o = s (A moves at 45 degrees to the joint). The normalised components
      differ (o_t = 10.4 um, s_t = G_II/(0.386307 c) = 17.3 um), the joint breaks at
      o = s = 9.26 um with a = 0.87, b = 0.49, ratio 0.757.
    - "equal": the direction through (o_p + o_t/sqrt2, s_p + s_t/sqrt2), where a = b =
      1/sqrt2 at breakage: ratio 0.5.
    Checked: state 3, 0 < ratio < 1, the ratio equals the law's a^2/(a^2+b^2) at the
    analytical break point within 0.01 (one step moves it by ~1e-3), the ratio agrees
    with the components from the opening and slip of the breaking step within 1e-9,
    and the break point along the path is within one step's displacement.
    """
    mat = rock()
    o_p, o_t, fs, s_p, s_t = limits(mat)
    if case == "45deg":
        dirn = np.array([1.0, 1.0]) / math.sqrt(2.0)
    else:
        dirn = np.array([o_p + o_t / math.sqrt(2.0), s_p + s_t / math.sqrt(2.0)])
        dirn /= np.linalg.norm(dirn)
    w, a, b = mixed_break_point(o_p, o_t, s_p, s_t, dirn)
    assert a < 1 and b < 1
    expected = a * a / (a * a + b * b)
    if case == "equal":
        assert expected == pytest.approx(0.5, abs=1e-9)

    velocity_dir = dirn[0] * N_JOINT + dirn[1] * T_JOINT
    rig, d_step = driven(device, mat, velocity_dir, w)
    rig.run_until_broken(int(1.5 * TARGET_STEPS))
    H = rig.history()
    ratio = H["ratio"][-1]
    assert H["state"][-1] == JOINT_MIXED, H["state"][-1]
    assert 0.0 < ratio < 1.0
    assert abs(ratio - expected) < 1e-2, (ratio, expected)
    o, s = H["o"][-1], H["s"][-1]
    ab, bb = (o - o_p) / o_t, (s - s_p) / s_t
    assert ratio == pytest.approx(ab * ab / (ab * ab + bb * bb), abs=1e-9)
    assert math.hypot(o, s) >= w * (1 - 1e-9) and math.hypot(o, s) < w + d_step * (1 + 1e-9)
