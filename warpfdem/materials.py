"""Material parameters with units and validation, and the constants derived from them.

Every number is SI: density [kg/m^3], moduli and strengths [Pa], fracture energies
[J/m^2], angles in degrees, penalties [Pa]. The model is 2-D per unit thickness.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from .errors import ConfigError

#: Area under the Evans-Marathe softening curve z(D) on [0, 1] (spec section 4).
SOFTENING_AREA = 0.386307

#: Softening-length conventions: "energy" dissipates exactly G after the peak (default);
#: "ygeo" uses o_t = 3 G / f_t as Y-Geo does (dissipates 1.159 G), for comparisons only.
SOFTENING_CONVENTIONS = ("energy", "ygeo")

PLANES = ("strain", "stress")


@dataclass(frozen=True)
class Material:
    """Bulk and fracture properties of one material.

    density: mass density [kg/m^3]
    youngs_modulus: input (intact-continuum) Young's modulus E [Pa]
    poisson_ratio: Poisson's ratio nu [-], -1 < nu < 0.5
    tensile_strength: f_t [Pa]
    cohesion: c [Pa]
    internal_friction_deg: phi_i, friction angle of the intact joints [deg]
    fracture_friction_deg: phi_f, friction angle of broken faces (contact) [deg]
    mode1_energy: G_I [J/m^2]
    mode2_energy: G_II [J/m^2]
    fracture_penalty: p_f [Pa] (0 = 10 * E)
    contact_penalty: p_n [Pa] (0 = 10 * E)
    tangential_penalty: p_t [Pa] (0 = 0.1 * p_n... see `contact_tangential_penalty`)
    damping: beta in eta = 2 h beta sqrt(E rho) for the element viscous stress [-], 0 <= beta <= 1
    softening: "energy" (default) or "ygeo" (compatibility)
    """

    density: float = 2700.0
    youngs_modulus: float = 30e9
    poisson_ratio: float = 0.25
    tensile_strength: float = 5e6
    cohesion: float = 20e6
    internal_friction_deg: float = 30.0
    fracture_friction_deg: float = 30.0
    mode1_energy: float = 10.0
    mode2_energy: float = 50.0
    fracture_penalty: float = 0.0
    contact_penalty: float = 0.0
    tangential_penalty: float = 0.0
    damping: float = 0.0
    softening: str = "energy"

    def __post_init__(self):
        errors = []

        def need(name, ok, what):
            if not ok and not any(e.startswith(f"material.{name} ") for e in errors):
                errors.append(f"material.{name} = {getattr(self, name)!r}: {what}")

        for f in fields(self):
            if f.name != "softening":
                val = getattr(self, f.name)
                if not (isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val)):
                    need(f.name, False, "must be a finite number")
        if errors:  # the range checks below need numbers
            raise ConfigError("\n".join(errors))
        need("density", self.density > 0, "must be > 0 [kg/m^3]")
        need("youngs_modulus", self.youngs_modulus > 0, "must be > 0 [Pa]")
        need("poisson_ratio", -1.0 < self.poisson_ratio < 0.5, "must satisfy -1 < nu < 0.5")
        need("tensile_strength", self.tensile_strength > 0, "must be > 0 [Pa]")
        need("cohesion", self.cohesion > 0, "must be > 0 [Pa]")
        need("internal_friction_deg", 0 <= self.internal_friction_deg < 90, "must be in [0, 90) degrees")
        need("fracture_friction_deg", 0 <= self.fracture_friction_deg < 90, "must be in [0, 90) degrees")
        need("mode1_energy", self.mode1_energy > 0, "must be > 0 [J/m^2]")
        need("mode2_energy", self.mode2_energy > 0, "must be > 0 [J/m^2]")
        for name in ("fracture_penalty", "contact_penalty", "tangential_penalty"):
            need(name, getattr(self, name) >= 0, "must be >= 0 [Pa] (0 picks the default)")
        need("damping", 0 <= self.damping <= 1, "must be in [0, 1]")
        need("softening", self.softening in SOFTENING_CONVENTIONS, f"must be one of {SOFTENING_CONVENTIONS}")
        if errors:  # every problem at once, one line each
            raise ConfigError("\n".join(errors))

    # --- derived constants -------------------------------------------------------------
    def lame(self, plane: str = "strain") -> tuple[float, float]:
        """(lambda, mu) [Pa] of the 2-D law; plane stress uses the reduced lambda."""
        E, nu = self.youngs_modulus, self.poisson_ratio
        mu = E / (2.0 * (1.0 + nu))
        if plane == "strain":
            lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
        elif plane == "stress":
            lam = E * nu / (1.0 - nu * nu)
        else:
            raise ConfigError(f"solver.plane = {plane!r}: must be one of {PLANES}")
        return lam, mu

    def p_wave_modulus(self, plane: str = "strain") -> float:
        """lambda + 2 mu [Pa]."""
        lam, mu = self.lame(plane)
        return lam + 2.0 * mu

    @property
    def joint_penalty(self) -> float:
        """p_f [Pa]."""
        return self.fracture_penalty if self.fracture_penalty > 0 else 10.0 * self.youngs_modulus

    @property
    def normal_contact_penalty(self) -> float:
        """p_n [Pa]."""
        return self.contact_penalty if self.contact_penalty > 0 else 10.0 * self.youngs_modulus

    @property
    def contact_tangential_penalty(self) -> float:
        """p_t [Pa]."""
        return self.tangential_penalty if self.tangential_penalty > 0 else self.normal_contact_penalty

    @property
    def viscosity_coefficient(self) -> float:
        """2 beta sqrt(E rho) [Pa s / m]; times the element size h gives eta [Pa s]."""
        return 2.0 * self.damping * math.sqrt(self.youngs_modulus * self.density)

    @property
    def softening_factor(self) -> float:
        """k in o_t = G / (k f_t): the area under z(D), or 1/3 for the Y-Geo convention."""
        return SOFTENING_AREA if self.softening == "energy" else 1.0 / 3.0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class JointProperties:
    """Cohesive-joint constants of an interface between two materials."""

    tensile_strength: float
    cohesion: float
    tan_internal_friction: float
    mode1_energy: float
    mode2_energy: float
    penalty: float
    softening_factor: float

    @classmethod
    def between(cls, a: Material, b: Material) -> "JointProperties":
        """The interface is as weak as its weaker side and as stiff as its stiffer side."""
        return cls(
            tensile_strength=min(a.tensile_strength, b.tensile_strength),
            cohesion=min(a.cohesion, b.cohesion),
            tan_internal_friction=math.tan(math.radians(min(a.internal_friction_deg, b.internal_friction_deg))),
            mode1_energy=min(a.mode1_energy, b.mode1_energy),
            mode2_energy=min(a.mode2_energy, b.mode2_energy),
            penalty=max(a.joint_penalty, b.joint_penalty),
            softening_factor=a.softening_factor if a.softening == b.softening else SOFTENING_AREA,
        )

