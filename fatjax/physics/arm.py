"""Rigid planar n-link arm: kinematics and rigid-body dynamics (eq 1, eq 43).

Joint angles are relative (q_i is link i's angle to link i-1), link i's absolute
angle is theta_i = q_1 + ... + q_i. All lengths in m, masses in kg, inertias in
kg m^2 (about the link's centre of mass), angles in rad.

The 2-link arm uses the closed form of the paper's eq 43 (cheapest); any other n
uses the generic planar model (centre-of-mass Jacobians for D(q), autodiff for
the Coriolis term). Both are pure functions of (params, q, q').
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from fatjax.physics import trig
from fatjax.util.lanes import Lanes


class ArmParams(NamedTuple):
    """Physical constants of the arm. Every leaf is an array.

    link_lengths: (n,) m; link_com: (n,) m, distance of each COM from its joint;
    link_masses: (n,) kg; link_inertias: (n,) kg m^2; gravity: () m/s^2 (acts along -y).
    """

    link_lengths: Array
    link_com: Array
    link_masses: Array
    link_inertias: Array
    gravity: Array


def absolute_angles(q: Array) -> Array:
    """(n,) relative joint angles -> (n,) absolute link angles."""
    return jnp.stack(_running_sum([q[i] for i in range(q.shape[0])]))


def _running_sum(xs: list[Array]) -> list[Array]:
    # Unrolled over the (static, small) number of links: scalar ops fuse into few
    # XLA kernels, where cumsum would lower to reduce-window calls (docs/model.md §14.5).
    out, acc = [], None
    for x in xs:
        acc = x if acc is None else acc + x
        out.append(acc)
    return out


def _tail_sums(xs: list[Array]) -> list[Array]:
    """[x_j + ... + x_{n-1} for j in range(n)]."""
    return _running_sum(xs[::-1])[::-1]


class LinkTrig(NamedTuple):
    """sin and cos of a configuration's angles, computed once and shared by the kinematics and
    dynamics of one evaluation (`link_trig`): each a tuple of n 0-d arrays (dimensionless).

    sin_abs[i], cos_abs[i]: of the absolute link angle theta_i = q_1 + ... + q_i;
    sin_rel[i], cos_rel[i]: of the relative joint angle q_i (entry 0 is theta_0's: q_1 = theta_1).
    """

    sin_abs: tuple
    cos_abs: tuple
    sin_rel: tuple
    cos_rel: tuple


def link_trig(q: Array) -> LinkTrig:
    """The LinkTrig of joint angles q (n,) rad (an array or a Lanes): 2n - 1 sincos evaluations.

    Why: every function below needs sines and cosines of the same few angles, and each
    evaluation of trig.sincos under vmap is a polynomial kernel of ~40 operations; computed per
    call they were 62% of the tuning loss's forward program (docs/performance.md) and about half
    of its gradient's tracing time, so a stage computes them once (fatjax.sim.loop, fatjax.sim.fast)
    and passes them on (`tr=`)."""
    n = q.shape[0]
    th = _running_sum([q[i] for i in range(n)])
    angles = th + [q[i] for i in range(1, n)]  # the 2n - 1 distinct angles (q_1 = theta_1)
    if isinstance(q, Lanes):
        # Scalar code stays scalar (fatjax.util.lanes): one sincos per angle.
        sc = [trig.sincos(a) for a in angles]
        sin_all, cos_all = [a[0] for a in sc], [a[1] for a in sc]
    else:
        # One elementwise evaluation of the stacked angles: the same values, a third of the program.
        s_vec, c_vec = trig.sincos(jnp.stack(angles))
        sin_all, cos_all = [s_vec[i] for i in range(2 * n - 1)], [c_vec[i] for i in range(2 * n - 1)]
    rel = [0] + list(range(n, 2 * n - 1))
    return LinkTrig(tuple(sin_all[:n]), tuple(cos_all[:n]), tuple(sin_all[i] for i in rel), tuple(cos_all[i] for i in rel))


TASK_SPACES = {2: "h = (x, y): end-effector position, m", 3: "h = (x, y, phi): position in m, orientation phi = q1 + q2 + q3 in rad"}


def check_task_space(n: int) -> None:
    """Raise ValueError unless a square n-dimensional planar task space exists (n = 2, 3).

    The paper's controllers need a square J; a planar arm's task has at most the
    three coordinates (x, y, phi), so n >= 4 would be redundant (J not square).
    The dynamics (mass_matrix_generic, bias_forces_generic) work for any n.
    """
    if n not in TASK_SPACES:
        raise ValueError(
            f"robot.link_lengths: {n}-link arms have no square planar task space (supported: n = 2, 3; "
            "the planar task (x, y, phi) has at most 3 coordinates)"
        )


def _vec(parts: list, like: Array) -> Array:
    """jnp.stack(parts), or a Lanes when `like` (the joint vector) is one (fatjax.util.lanes)."""
    return Lanes(parts) if isinstance(like, Lanes) else jnp.stack(parts)


def forward_kinematics(lengths: Array, q: Array, tr: LinkTrig | None = None) -> Array:
    """End-effector task vector h (eq 3), shape (n,); tr: q's link_trig, if already computed.

    n = 2: h = (x, y) in m. n = 3: h = (x, y, phi), phi = q1 + q2 + q3 in rad, the
    end-effector orientation (the task space must be n-dimensional for the paper's
    square-Jacobian controllers). Other n raise ValueError (check_task_space).
    """
    n = q.shape[0]
    check_task_space(n)
    tr = link_trig(q) if tr is None else tr
    x = sum(lengths[i] * tr.cos_abs[i] for i in range(n))
    y = sum(lengths[i] * tr.sin_abs[i] for i in range(n))
    if n == 2:
        return _vec([x, y], q)
    return _vec([x, y, _running_sum([q[i] for i in range(n)])[-1]], q)


def jacobian(lengths: Array, q: Array, tr: LinkTrig | None = None) -> Array:
    """Task Jacobian J(q) = dh/dq, shape (n, n) (eq 4; as printed in eq 43 for n = 2); tr: q's link_trig.

    For n = 3, det J = l1 l2 sin q2: singular only where the first two links align.
    """
    n = q.shape[0]
    check_task_space(n)
    tr = link_trig(q) if tr is None else tr
    # d x_tip / d q_j sums the links from j outwards.
    sx = _tail_sums([lengths[i] * tr.sin_abs[i] for i in range(n)])
    cx = _tail_sums([lengths[i] * tr.cos_abs[i] for i in range(n)])
    rows = [_vec([-v for v in sx], q), _vec(cx, q)]
    if n >= 3:
        rows.append(jnp.ones_like(q))
    return _vec(rows, q)


def jacobian_dot_qdot(lengths: Array, q: Array, qd: Array, tr: LinkTrig | None = None) -> Array:
    """J'(q, q') q', shape (n,): the velocity-product part of h'' (eq 5); tr: q's link_trig."""
    n = q.shape[0]
    check_task_space(n)
    tr = link_trig(q) if tr is None else tr
    thd = _running_sum([qd[i] for i in range(n)])
    # Each link contributes its centripetal term -l_i theta_i'^2 (cos, sin).
    ax = -sum(lengths[i] * tr.cos_abs[i] * thd[i] ** 2 for i in range(n))
    ay = -sum(lengths[i] * tr.sin_abs[i] * thd[i] ** 2 for i in range(n))
    if n == 2:
        return _vec([ax, ay], q)
    return _vec([ax, ay, jnp.zeros_like(ax)], q)


def com_jacobians(p: ArmParams, q: Array) -> Array:
    """Jacobians of the link centres of mass, shape (n, 2, n): [link i, (x, y), joint j]."""
    n = q.shape[0]
    th = absolute_angles(q)
    i = jnp.arange(n)[:, None]
    k = jnp.arange(n)[None, :]
    # Lever of link k in COM i: the full link before i, the COM offset at i, nothing after.
    lever = jnp.where(k < i, p.link_lengths[None, :], jnp.where(k == i, p.link_com[:, None], 0.0))
    sin_th, cos_th = trig.sincos(th)
    seg_x = lever * cos_th[None, :]
    seg_y = lever * sin_th[None, :]
    # Joint j turns every segment k >= j: reversed cumulative sums over k.
    dx = -jnp.cumsum(seg_y[:, ::-1], axis=1)[:, ::-1]
    dy = jnp.cumsum(seg_x[:, ::-1], axis=1)[:, ::-1]
    return jnp.stack([dx, dy], axis=1)


def mass_matrix_generic(p: ArmParams, q: Array, masses: Array | None = None) -> Array:
    """D(q) of a planar n-link chain from COM Jacobians, (n, n), kg m^2."""
    m = p.link_masses if masses is None else masses
    n = q.shape[0]
    jc = com_jacobians(p, q)
    jw = (jnp.arange(n)[:, None] >= jnp.arange(n)[None, :]).astype(q.dtype)
    return jnp.einsum("i,iaj,iak->jk", m, jc, jc) + jnp.einsum("i,ij,ik->jk", p.link_inertias, jw, jw)


def bias_forces_generic(p: ArmParams, q: Array, qd: Array, masses: Array | None = None) -> Array:
    """C(q, q') q' + g(q) of a planar n-link chain by Lagrange's equations, (n,), N m."""
    m = p.link_masses if masses is None else masses

    def d_of(qq: Array) -> Array:
        return mass_matrix_generic(p, qq, m)

    # C q' = D' q' - 1/2 d/dq (q'^T D q');  g = dV/dq.
    _, ddot = jax.jvp(d_of, (q,), (qd,))
    grad_ke = jax.grad(lambda qq: 0.5 * qd @ d_of(qq) @ qd)(q)
    grav = jax.grad(lambda qq: potential_energy(p, qq, m))(q)
    return ddot @ qd - grad_ke + grav


def mass_matrix(p: ArmParams, q: Array, masses: Array | None = None, tr: LinkTrig | None = None) -> Array:
    """Joint-space inertia D(q), shape (n, n), kg m^2.

    masses overrides p.link_masses (the payload changes the last link's mass); tr: q's link_trig
    (read by the 2-link closed form only).
    """
    m = p.link_masses if masses is None else masses
    if q.shape[0] == 2:
        l1, lc1, lc2 = p.link_lengths[0], p.link_com[0], p.link_com[1]
        m1, m2 = m[0], m[1]
        i1, i2 = p.link_inertias[0], p.link_inertias[1]
        c2 = (link_trig(q) if tr is None else tr).cos_rel[1]
        d22 = m2 * lc2**2 + i2
        d12 = d22 + m2 * l1 * lc2 * c2
        d11 = m1 * lc1**2 + i1 + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * c2) + i2
        return _vec([_vec([d11, d12], q), _vec([d12, d22], q)], q)
    return mass_matrix_generic(p, q, m)


def potential_energy(p: ArmParams, q: Array, masses: Array | None = None) -> Array:
    """Gravitational potential energy, J (y up)."""
    m = p.link_masses if masses is None else masses
    th = absolute_angles(q)
    s = trig.sin(th)
    joint_y = jnp.concatenate([jnp.zeros(1, q.dtype), jnp.cumsum(p.link_lengths * s)[:-1]])
    return p.gravity * jnp.sum(m * (joint_y + p.link_com * s))


def bias_forces(p: ArmParams, q: Array, qd: Array, masses: Array | None = None, tr: LinkTrig | None = None) -> Array:
    """C(q, q') q' + g(q), shape (n,), N m (eq 43 for n = 2); tr: q's link_trig (2-link closed form only)."""
    m = p.link_masses if masses is None else masses
    if q.shape[0] == 2:
        l1, lc1, lc2 = p.link_lengths[0], p.link_com[0], p.link_com[1]
        m1, m2 = m[0], m[1]
        tr = link_trig(q) if tr is None else tr
        s2 = tr.sin_rel[1]
        hcor = m2 * l1 * lc2 * s2
        cq1, cq2 = -2.0 * hcor * (qd[0] * qd[1] + 0.5 * qd[1] ** 2), hcor * qd[0] ** 2
        c1, c12 = tr.cos_abs[0], tr.cos_abs[1]  # theta_2 = q1 + q2
        g = p.gravity
        # eq 43 prints an extra g inside g1 (misprint, docs/model.md §2.2).
        g1 = m1 * lc1 * g * c1 + m2 * g * (lc2 * c12 + l1 * c1)
        g2 = m2 * lc2 * g * c12
        return _vec([cq1 + g1, cq2 + g2], q)
    return bias_forces_generic(p, q, qd, m)


def kinetic_energy(p: ArmParams, q: Array, qd: Array, masses: Array | None = None) -> Array:
    """q'^T D(q) q' / 2, J."""
    return 0.5 * qd @ mass_matrix(p, q, masses) @ qd


def matvec(a: Array, x: Array) -> Array:
    """a @ x for a small matrix a (m, k) and x (k,), unrolled over k (static) into elementwise
    ops: XLA:CPU fuses these into their neighbours, where a dot is a kernel of its own (docs/model.md §14.5).
    A Lanes x (fatjax.util.lanes) gives a Lanes, computed entry by entry."""
    if isinstance(x, Lanes) or isinstance(a, Lanes):
        return Lanes(_row_dot([a[i, j] for j in range(a.shape[1])], x) for i in range(a.shape[0]))
    acc = a[:, 0] * x[0]
    for j in range(1, a.shape[1]):
        acc = acc + a[:, j] * x[j]
    return acc


def matvec_t(a: Array, x: Array) -> Array:
    """a^T @ x, like matvec (without forming a transposed copy of a for a Lanes x)."""
    if isinstance(x, Lanes) or isinstance(a, Lanes):
        return Lanes(_row_dot([a[j, i] for j in range(a.shape[0])], x) for i in range(a.shape[1]))
    return matvec(a.T, x)


def _row_dot(row: list[Array], x: Array) -> Array:
    acc = row[0] * x[0]
    for j in range(1, len(row)):
        acc = acc + row[j] * x[j]
    return acc


def small_solve(a: Array, b: Array) -> Array:
    """Solve a x = b, b of shape (n,), closed form (Cramer) for n = 2, 3 (docs/model.md §6); for n = 2 a
    Lanes b gives a Lanes x."""
    n = a.shape[0]
    if n == 2:
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        x = [(a[1, 1] * b[0] - a[0, 1] * b[1]) / det, (a[0, 0] * b[1] - a[1, 0] * b[0]) / det]
        return Lanes(x) if isinstance(b, Lanes) else jnp.stack(x)
    if n == 3:
        det = (
            a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
            - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
            + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
        )
        cols = []
        for k in range(3):
            ak = jnp.stack([b if j == k else a[:, j] for j in range(3)], axis=1)
            cols.append(
                ak[0, 0] * (ak[1, 1] * ak[2, 2] - ak[1, 2] * ak[2, 1])
                - ak[0, 1] * (ak[1, 0] * ak[2, 2] - ak[1, 2] * ak[2, 0])
                + ak[0, 2] * (ak[1, 0] * ak[2, 1] - ak[1, 1] * ak[2, 0])
            )
        return jnp.stack(cols) / det
    return jnp.linalg.solve(a, b)


def elbow_cosine(lengths: Array, point: Array) -> Array:
    """cos q2 of a 2-link arm whose tip is at point (m): |cos q2| > 1 where the point is out of reach."""
    l1, l2 = lengths[0], lengths[1]
    return (point[0] ** 2 + point[1] ** 2 - l1**2 - l2**2) / (2.0 * l1 * l2)


def inverse_kinematics_2link(lengths: Array, point: Array) -> Array:
    """Elbow-up (q2 > 0) joint angles placing a 2-link arm's tip at point (m); a point out of reach
    is clamped onto the workspace's edge (plant.start_reachable says which)."""
    l1, l2 = lengths[0], lengths[1]
    x, y = point[0], point[1]
    c2 = elbow_cosine(lengths, point)
    q2 = jnp.arccos(jnp.clip(c2, -1.0, 1.0))
    q1 = jnp.arctan2(y, x) - jnp.arctan2(l2 * trig.sin(q2), l1 + l2 * trig.cos(q2))
    return jnp.stack([q1, q2])


def wrist_point(lengths: Array, point: Array, orientation: Array) -> Array:
    """(2,) m: the tip of link 2 of a 3-link arm whose tip is at point (2,) m with orientation phi () rad."""
    return point - lengths[2] * jnp.stack([trig.cos(orientation), trig.sin(orientation)])


def inverse_kinematics_3link(lengths: Array, point: Array, orientation: Array) -> Array:
    """Joint angles (3,) placing a 3-link arm's tip at point (2,) m with orientation phi () rad.

    Closed form: the wrist (tip of link 2) is point - l3 (cos phi, sin phi); links 1, 2
    reach it elbow up (q2 > 0); q3 = phi - q1 - q2.
    """
    q12 = inverse_kinematics_2link(lengths[:2], wrist_point(lengths, point, orientation))
    return jnp.concatenate([q12, (orientation - q12[0] - q12[1])[None]])
