"""The fused split step: the joint law evaluated inside the triangle kernel (issue 20, target 2).

A study kernel: the Solver does not use it (studies/bench_core/fused_step.py drives and
times it; tests/test_fused_step.py holds it to the Solver's step bit for bit).

split_step reads the forces joint_forces wrote (16 B per joint written and read again, and
joint_forces reads the joint's four nodes: 32 B). Here each split triangle evaluates
joints.joint_law for every joint on its edges, both sides of a joint from the same inputs
with the same arithmetic, so both get the same bits and no force goes through memory; the
price is that each side reads the joint and its partner's two nodes (bytes counted in
studies/bench_core/README.md, "CUDA without a GPU").

One kernel reading a partner's nodes while another thread moves them needs two things
split_step does not:
  * u in two buffers: step n reads u_in (u^n) and writes st.u (u^{n+1}); the driver swaps
    them every step. v stays in place (the law reads no velocity, the CST only its own
    nodes').
  * the damage in two buffers: both sides read D^n from a.damage; side A (the joint's slot
    c even) writes D^{n+1} into damage_out. Damage only grows and most joints keep theirs,
    so side A writes only where damage_out is out of date: where D^{n+1} != D^n or the
    joint's damage changed at the step before (stale[j] = 1: damage_out still holds
    D^{n-1}). The current damage of every joint is the elementwise max of the two buffers.
Breakage (joint_state, mode_ratio, broke) stays in place: a side that reads a joint side A
broke in the same step returns the zero force it would have computed.
"""

import functools
import types

import warp as wp

from .joints import JOINT_INTACT
from .structs import fill


@functools.lru_cache(maxsize=None)
def make_fused(scalar):
    """The fused step for one float type."""
    from . import kernels_for  # the package's kernels (compiled once per type)

    S = scalar
    V = wp.types.vector(2, S)
    V3 = wp.types.vector(3, S)
    k = kernels_for(S)
    step, joints = k.step, k.joints
    JointStep, SplitMesh, StepState = joints.JointStep, step.SplitMesh, step.StepState
    NodeBC, Clock, StepParams = step.NodeBC, step.Clock, step.StepParams

    @wp.struct
    class FusedJoints:
        """The damage buffer a step writes (D^{n+1}) and, per joint, whether it is out of date
        (stale: its damage changed at the previous step)."""
        damage_out: wp.array(dtype=V3)
        stale: wp.array(dtype=wp.uint8)

    @wp.func
    def edge_law(c: int, own: bool, a: JointStep, fj: FusedJoints):
        """The forces [N/m] of the joint on a triangle edge on the edge's start and end node.

        c = tri_edge_joint of the edge (-1: no joint; 2j: side A, 2j + 1: side B; see
        step.edge_joint_slots). The law runs here on a.u (u^n) and a.damage (D^n); side A,
        if own, stores the new damage into fj and the breakage.
        """
        g1 = V(S(0.0), S(0.0))
        g2 = V(S(0.0), S(0.0))
        sign = 1
        if c >= 0:
            j = c >> 1
            sign = 1 - 2 * (c & 1)
            if a.joint_state[j] == JOINT_INTACT:
                u0, u1, u2, u3 = joints.joint_u(a.u, a.joint_ends[j])
                Dp = a.damage[j]
                f1x, f1y, f2x, f2y, D1, Dm, D2, nbroken, amax, bmax = joints.joint_law(j, a, u0, u1, u2, u3, Dp)
                g1 = V(f1x, f1y)
                g2 = V(f2x, f2y)
                if sign == 1 and own:
                    changed = D1 != Dp[0] or Dm != Dp[1] or D2 != Dp[2]
                    was = fj.stale[j] != wp.uint8(0)
                    if changed or was:
                        fj.damage_out[j] = V3(D1, Dm, D2)
                    if changed != was:
                        fj.stale[j] = wp.uint8(wp.where(changed, 1, 0))
                    joints.break_joint(j, a, nbroken, amax, bmax)
        # as split_step reads joint_forces' output: side A's nodes take (f1, f2), side B's (-f2, -f1)
        if sign == 1:
            return g1 * S(sign), g2 * S(sign)
        return g2 * S(sign), g1 * S(sign)

    def fused_kernel(bounds, name, edge_loop):
        def fused_step(mesh: SplitMesh, st: StepState, a: JointStep, fj: FusedJoints, nbc: NodeBC, clock: Clock,
                       p: StepParams):
            """One step of a split triangle with the law of the joints on its edges (see the module).

            a.u: u^n (read), st.u: u^{n+1} (written); the rest as split_step.
            """
            lane = wp.tid()
            n_split = mesh.n_split
            t = wp.min(lane, n_split - 1)
            own = lane < n_split
            n0 = 3 * t
            tej = mesh.tri_edge_joint
            # edge k runs from node k to k + 1; the sums are split_step's (triangle_joint_forces)
            fj0 = V(S(0.0), S(0.0))
            fj1 = V(S(0.0), S(0.0))
            fj2 = V(S(0.0), S(0.0))
            for k in range(3):
                fa, fb = edge_law(tej[n0 + k], own, a, fj)
                if k == 0:
                    fj0 = fa
                    fj1 = fb
                elif k == 1:
                    fj1 = fj1 + fa
                    fj2 = fb
                else:
                    fj2 = fj2 + fa
                    fj0 = fj0 + fb
            w = step.split_triangle_with(t, own, a.u, fj0, fj1, fj2, mesh, st, nbc, clock, p)
            step.add_block_work(w, lane, st, p)

        # edge_loop: the three edges' law as one loop (one live evaluation: fewer registers)
        # instead of unrolled three times
        options = {"max_unroll": 0} if edge_loop else None
        return wp.kernel(fused_step, name=name, enable_backward=False, module="unique", launch_bounds=bounds,
                         module_options=options)

    # split_step's launch bound (128 registers in float32) or none, the edges unrolled or in a
    # loop: which is fastest is the GPU's to say (studies/bench_core/cuda_registers.py counts
    # their registers without one)
    names = {(loop, bounded): f"fused_step{'_loop' if loop else ''}{'' if bounded else '_unbounded'}"
             for loop in (False, True) for bounded in (True, False)}
    variants = {name: fused_kernel(step.SPLIT_BOUNDS if bounded else None, name, loop)
                for (loop, bounded), name in names.items()}

    def fused_joints(damage_out, stale):
        """The FusedJoints of a damage buffer and a stale flag array (uint8, one per joint)."""
        return fill(FusedJoints, damage_out=damage_out, stale=stale)

    def launch_fused_step(mesh, st, a, fj, nbc, clk, p, device, variant="fused_step"):
        """A fused_step variant over mesh's split triangles (in blocks, as split_step)."""
        step.launch_split_blocks(variants[variant], mesh.n_split, [mesh, st, a, fj, nbc, clk, p], device)

    return types.SimpleNamespace(FusedJoints=FusedJoints, fused_joints=fused_joints, launch_fused_step=launch_fused_step,
                                 variants=variants, edge_law=edge_law)
