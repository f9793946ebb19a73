"""Output fields, evaluated at output intervals only: element stress and energies."""

import types

import warp as wp

from .cst import MAT_LAMBDA, MAT_MU, make_cst, material_row


def make_fields(scalar):
    S = scalar
    V = wp.types.vector(2, S)
    V3 = wp.types.vector(3, S)
    MR = material_row(S)
    cst = make_cst(S)

    @wp.kernel(enable_backward=False, module="unique")
    def triangle_fields(
        X: wp.array(dtype=V),
        u: wp.array(dtype=V),
        tri_nodes: wp.array(dtype=wp.vec3i),
        tri_material: wp.array(dtype=wp.int32),
        tri_rigid: wp.array(dtype=wp.int32),
        mat: wp.array(dtype=MR),
        stress: wp.array(dtype=V3),
        elastic_energy: wp.array(dtype=wp.float64),
    ):
        """Cauchy stress (xx, yy, xy) [Pa] and stored elastic energy [J/m] of each triangle
        (zero for rigid bodies' triangles: they carry no element forces)."""
        t = wp.tid()
        if tri_rigid[t] != 0:
            stress[t] = V3(S(0.0), S(0.0), S(0.0))
            elastic_energy[t] = wp.float64(0.0)
            return
        nd = tri_nodes[t]
        X0 = X[nd[0]]
        u0 = u[nd[0]]
        H, det = cst.displacement_gradient(X[nd[1]] - X0, X[nd[2]] - X0, u[nd[1]] - u0, u[nd[2]] - u0)
        props = mat[tri_material[t]]
        T, J = cst.cauchy_stress(H, props[MAT_LAMBDA], props[MAT_MU])
        stress[t] = V3(T[0, 0], T[1, 1], T[0, 1])
        elastic_energy[t] = wp.float64(0.5) * wp.float64(det) * cst.energy_density(H, props[MAT_LAMBDA], props[MAT_MU])

    @wp.kernel(enable_backward=False, module="unique")
    def kinetic_energy(v: wp.array(dtype=V), mass: wp.array(dtype=S), energy: wp.array(dtype=wp.float64)):
        """1/2 m |v|^2 of each node [J/m]."""
        i = wp.tid()
        vi = v[i]
        energy[i] = wp.float64(0.5) * wp.float64(mass[i]) * wp.float64(wp.dot(vi, vi))

    @wp.kernel(enable_backward=False, module="unique")
    def midstep_displacement(u: wp.array(dtype=V), v: wp.array(dtype=V), dt: S, out: wp.array(dtype=V)):
        """u^{n+1/2} = u^{n+1} - dt/2 v^{n+1/2}: the displacement that pairs with the half-step velocity."""
        i = wp.tid()
        out[i] = u[i] - v[i] * (S(0.5) * dt)

    return types.SimpleNamespace(triangle_fields=triangle_fields, kinetic_energy=kinetic_energy,
                                 midstep_displacement=midstep_displacement)
