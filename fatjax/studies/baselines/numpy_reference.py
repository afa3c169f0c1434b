"""Independent numpy reference of the fatjax simulation (docs/model.md §2-§14).

This module is a second, separate reading of the model's equations (docs/model.md),
written without looking at the JAX package, so that the two can be cross-checked. It is
also the "numpy RK4" and "scipy solve_ivp" baseline of the benchmark.

Simulated: a two-link planar arm driven by DC motors (paper eq 1, 2, 43) pressing
on a wall (eq 44), with an optional payload on link 2, under either

* the proposed FAT impedance controller (docs/model.md §10; reference "filtered" or "exact"), or
* the reconstructed standard FAT controller of Huang & Chien (docs/model.md §11).

Everything that evolves in time -- plant (q, q', I), target impedance h_t,
reference model h_r, adaptive weights and the metric integrals -- is one flat
state vector y, integrated with classic RK4 at fixed dt (``simulate_rk4``) or
handed to scipy (``make_ode``, ``simulate_solve_ivp``).

Conventions: diagonal gain matrices are stored as vectors; the adaptation
rate of the proposed law is 1/gamma (Gamma = gamma I, as in the paper); the
basis is z(t) = [1, cos wt, sin wt, ..., cos K wt, sin K wt], w = 2 pi / T_b.

Only numpy is imported at module level; scipy is imported lazily.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["simulate_rk4", "make_ode", "simulate_solve_ivp", "inverse_kinematics", "lyapunov_P"]

N_METRICS = 6  # mse_task, mse_desired, mse_reference, mse_current, energy, int |u|^2
_METRIC_NAMES = ("mse_task", "mse_desired", "mse_reference", "mse_current", "energy")


# ----------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------
def _vec(x, n):
    """A diagonal matrix given as list/scalar -> its diagonal as a float vector."""
    return np.array(np.broadcast_to(np.asarray(x, dtype=float), (n,)))


def lyapunov_P(Kp, Kd, Q):
    """Solve A^T P + P A = -Q, A = [[0, I], [-Kp, -Kd]], by Kronecker vectorisation."""
    Kp, Kd = np.asarray(Kp, float), np.asarray(Kd, float)
    n = Kp.size
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.diag(Kp), -np.diag(Kd)]])
    m = 2 * n
    eye = np.eye(m)
    # column-major vec: vec(A^T P) = (I kron A^T) vec P,  vec(P A) = (A^T kron I) vec P
    op = np.kron(eye, A.T) + np.kron(A.T, eye)
    P = np.linalg.solve(op, -np.asarray(Q, float).reshape(-1, order="F")).reshape((m, m), order="F")
    return 0.5 * (P + P.T)


def inverse_kinematics(point, l1, l2):
    """Joint angles (q1, q2) putting the end effector at `point`, elbow q2 > 0."""
    x, y = float(point[0]), float(point[1])
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if abs(c2) > 1.0:
        raise ValueError(f"point {point} is out of reach")
    q2 = math.acos(c2)
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def _quintic(tau):
    """s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and its first two tau-derivatives."""
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * tau**2)
    return s, ds, dds


# ----------------------------------------------------------------------------
# the model: parameters, time signals, right-hand side
# ----------------------------------------------------------------------------
class ReferenceModel:
    """Parameters and equations of one configured scenario."""

    def __init__(self, cfg):
        rob, mot = cfg["robot"], cfg["motor"]
        self.n = n = 2
        self.l1, self.l2 = (float(v) for v in rob["link_lengths"])
        self.lc1, self.lc2 = (float(v) for v in rob["link_com"])
        self.m1, self.m2 = (float(v) for v in rob["link_masses"])
        self.I1, self.I2 = (float(v) for v in rob["link_inertias"])
        self.grav = float(rob["gravity"])
        self.H = _vec(mot["torque_constant"], n)
        self.R = _vec(mot["resistance"], n)
        self.L = _vec(mot["inductance"], n)
        self.Kb = _vec(mot["back_emf"], n)

        self.xe = float(cfg["wall"]["position"])
        self.ke = float(cfg["wall"]["stiffness"])

        pay = cfg["payload"]
        self.dm2 = float(pay["mass"])
        self.t_on, self.t_off = float(pay["t_on"]), float(pay["t_off"])

        self.duration = float(cfg["simulation"]["duration"])
        self.dt = float(cfg["simulation"]["dt"])

        imp = cfg["impedance"]
        self.Mt = _vec(imp["inertia"], n)
        self.Bt = _vec(imp["damping"], n)
        self.Kt = _vec(imp["stiffness"], n)

        self._setup_trajectory(cfg["trajectory"])

        self.kind = cfg["controller"]["kind"]
        if self.kind == "proposed":
            self._setup_proposed(cfg["proposed"])
        elif self.kind == "standard":
            self._setup_standard(cfg["standard"])
        else:
            raise ValueError(f"unknown controller kind {self.kind!r}")
        self._layout()

    # -- configuration ------------------------------------------------------
    def _setup_trajectory(self, tr):
        self.traj = tr["kind"]
        self.start = np.asarray(tr["start"], float)
        if self.traj == "circle":
            c = tr
            self.center = np.asarray(c["center"], float)
            self.radius = float(c["radius"])
            self.period = float(c["period"])
        elif self.traj == "square":
            s = tr
            self.corners = np.asarray(s["corners"], float)
            self.side_time = float(s["side_time"])
        elif self.traj == "hold":
            self.center = np.asarray(tr["center"], float)
        else:
            raise ValueError(f"unknown trajectory kind {self.traj!r}")

    def _setup_basis(self, terms, period):
        terms = int(terms)
        if terms < 1 or terms % 2 == 0:
            raise ValueError("basis_terms must be an odd positive integer")
        self.beta = terms
        self.harmonics = np.arange(1, (terms - 1) // 2 + 1, dtype=float)
        self.omega = 2.0 * math.pi / float(period)

    def _setup_proposed(self, p):
        n = self.n
        self.Kp = _vec(p["Kp"], n)
        self.Kd = _vec(p["Kd"], n)
        self.Kc = _vec(p["Kc"], n)
        self.rate_xi = 1.0 / float(p["gamma_xi"])  # Gamma_xi^-1
        self.rate_f = 1.0 / float(p["gamma_f"])  # Gamma_f^-1
        self.sigma_xi = float(p["sigma_xi"])
        self.sigma_f = float(p["sigma_f"])
        Q = np.diag(_vec(p["lyapunov_q"], 2 * n))
        self.P = lyapunov_P(self.Kp, self.Kd, Q)
        self.PB = self.P[:, n:]  # P B with B = [0; I]
        self.reference = p["reference"]
        if self.reference not in ("filtered", "exact"):
            raise ValueError(f"unknown reference reading {self.reference!r}")
        self._setup_basis(p["basis_terms"], p["basis_period"])

    def _setup_standard(self, p):
        n = self.n
        self.Lam = _vec(p["Lam"], n)
        self.Kd = _vec(p["Kd"], n)
        self.Kc = _vec(p["Kc"], n)
        self.qM, self.qC = float(p["qM"]), float(p["qC"])
        self.qg, self.qf = float(p["qg"]), float(p["qf"])
        self.sigma = float(p["sigma"])
        self._setup_basis(p["basis_terms"], p["basis_period"])

    def _layout(self):
        """Slices of the flat state vector."""
        n, b = self.n, self.beta
        parts = [("q", (n,)), ("qd", (n,)), ("I", (n,)), ("ht", (n,)), ("ht1", (n,))]
        if self.kind == "proposed":
            parts += [("hr", (n,)), ("hr1", (n,)), ("Wxi", (n * b, n)), ("Wf", (n * b, n))]
        else:
            parts += [("WM", (n, n, b)), ("WC", (n, n, b)), ("Wg", (n, b)), ("Wf", (n, b))]
        parts += [("metrics", (N_METRICS,))]
        self.slices, self.shapes, i = {}, {}, 0
        for name, shape in parts:
            size = int(np.prod(shape))
            self.slices[name] = slice(i, i + size)
            self.shapes[name] = shape
            i += size
        self.size = i

    def view(self, y, name):
        return y[self.slices[name]].reshape(self.shapes[name])

    # -- time signals (vectorised over t) -----------------------------------
    def basis(self, t):
        """z(t), shape t.shape + (beta,)."""
        t = np.asarray(t, float)
        wt = self.omega * t[..., None] * self.harmonics
        z = np.empty(t.shape + (self.beta,))
        z[..., 0] = 1.0
        z[..., 1::2] = np.cos(wt)
        z[..., 2::2] = np.sin(wt)
        return z

    def desired(self, t):
        """h_d, h_d', h_d'' at t, each shape t.shape + (2,)."""
        t = np.asarray(t, float)
        if self.traj == "circle":
            w = 2.0 * math.pi / self.period
            r, c = self.radius, self.center
            unit = np.empty(t.shape + (2,))  # (sin wt, -cos wt)
            unit[..., 0] = np.sin(w * t)
            unit[..., 1] = -np.cos(w * t)
            hd = c + r * unit
            hd1 = (r * w) * unit[..., ::-1] * np.array([-1.0, 1.0])
            hd2 = -(r * w * w) * unit
            return hd, hd1, hd2
        if self.traj == "square":
            Ts = self.side_time
            k = np.clip(np.floor(t / Ts), 0, 4).astype(int)
            done = t >= 4.0 * Ts
            tau = np.where(done, 0.0, t / Ts - k)
            k = np.where(done, 0, k)  # hold at corner 0 after the last side
            a = self.corners[k]
            d = self.corners[(k + 1) % 4] - a
            s, ds, dds = _quintic(tau)
            ds = np.where(done, 0.0, ds)
            dds = np.where(done, 0.0, dds)
            hd = a + s[..., None] * d
            return hd, ds[..., None] * d / Ts, dds[..., None] * d / Ts**2
        hd = np.broadcast_to(self.center, t.shape + (2,)).copy()
        return hd, np.zeros_like(hd), np.zeros_like(hd)

    def payload_active_step(self, k):
        return round(self.t_on / self.dt) <= k < round(self.t_off / self.dt)

    # -- initial state -------------------------------------------------------
    def initial_state(self):
        y = np.zeros(self.size)
        y[self.slices["q"]] = inverse_kinematics(self.start, self.l1, self.l2)
        hd, hd1, _ = self.desired(np.array(0.0))
        y[self.slices["ht"]] = hd
        y[self.slices["ht1"]] = hd1
        if self.kind == "proposed":
            y[self.slices["hr"]] = hd  # x_r(0) = [h_t(0); h_t'(0)]
            y[self.slices["hr1"]] = hd1
        return y  # q' = 0, I = 0, weights = 0, metric integrals = 0

    # -- right-hand side -----------------------------------------------------
    def deriv(self, y, z, hd, hd1, hd2, payload):
        """dy/dt for state y given the time signals; also returns (u, f_wall).

        z is the basis z(t) (beta,) for the standard controller and Z = 1_n kron z
        (n beta,) for the proposed one (see ``time_basis``).
        """
        l1, l2, lc1, lc2 = self.l1, self.l2, self.lc1, self.lc2
        q1, q2, qd1, qd2 = y[0:4].tolist()
        qd, I = y[2:4], y[4:6]  # noqa: E741 (I: the paper's motor currents)
        ht, ht1 = y[6:8], y[8:10]

        # kinematics (eq 43): h, J, h' = J q'
        c1, s1 = math.cos(q1), math.sin(q1)
        c12, s12 = math.cos(q1 + q2), math.sin(q1 + q2)
        c2, s2 = math.cos(q2), math.sin(q2)
        j11, j12 = -l1 * s1 - l2 * s12, -l2 * s12
        j21, j22 = l1 * c1 + l2 * c12, l2 * c12
        hx, hy = l1 * c1 + l2 * c12, l1 * s1 + l2 * s12
        h = np.array([hx, hy])
        hdot = np.array([j11 * qd1 + j12 * qd2, j21 * qd1 + j22 * qd2])
        J = np.array([[j11, j12], [j21, j22]])

        # wall (eq 44), read by the force sensor: F_ext = [f, 0]
        f_wall = self.ke * (hx - self.xe) if hx >= self.xe else 0.0
        Fext = np.array([f_wall, 0.0])

        # target impedance (eq 8)
        ht2 = hd2 + (-Fext - self.Bt * (ht1 - hd1) - self.Kt * (ht - hd)) / self.Mt

        dy = np.empty_like(y)
        if self.kind == "proposed":
            u, Id, hr = self._proposed(y, dy, z, h, hdot, J, ht, ht1, ht2)
        else:
            u, Id, hr = self._standard(y, dy, z, h, hdot, J, Fext, ht, ht1, ht2)

        # plant (eq 1, 43); the payload adds to m2 only (lc2, I2 unchanged)
        m1 = self.m1
        m2 = self.m2 + (self.dm2 if payload else 0.0)
        d11 = m1 * lc1**2 + self.I1 + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * c2) + self.I2
        d12 = m2 * lc2**2 + m2 * l1 * lc2 * c2 + self.I2
        d22 = m2 * lc2**2 + self.I2
        hc = m2 * l1 * lc2 * s2
        cq1 = -2.0 * hc * (qd1 * qd2 + 0.5 * qd2 * qd2)  # C(q, q') q'
        cq2 = hc * qd1 * qd1
        g = self.grav
        g1 = m1 * lc1 * g * c1 + m2 * g * (lc2 * c12 + l1 * c1)
        g2 = m2 * lc2 * g * c12
        tau1, tau2 = (self.H * I).tolist()
        r1 = tau1 - j11 * f_wall - cq1 - g1  # H I - J^T F_ext - C q' - g
        r2 = tau2 - j12 * f_wall - cq2 - g2
        det = d11 * d22 - d12 * d12
        qdd1 = (d22 * r1 - d12 * r2) / det
        qdd2 = (d11 * r2 - d12 * r1) / det

        dy[0:4] = (qd1, qd2, qdd1, qdd2)
        dy[4:6] = (u - self.R * I - self.Kb * qd) / self.L  # motor (eq 2)
        dy[6:8] = ht1
        dy[8:10] = ht2

        # metric integrands
        eh_t, eh_d, eh_r, eI = h - ht, h - hd, h - hr, I - Id
        m = dy[self.slices["metrics"]]
        m[0] = 0.5 * np.dot(eh_t, eh_t)
        m[1] = 0.5 * np.dot(eh_d, eh_d)
        m[2] = 0.5 * np.dot(eh_r, eh_r)
        m[3] = 0.5 * np.dot(eI, eI)
        m[4] = np.dot(u, I)
        m[5] = np.dot(u, u)
        return dy, u, f_wall

    def _proposed(self, y, dy, Z, h, hdot, J, ht, ht1, ht2):
        sl = self.slices
        hr, hr1 = y[sl["hr"]], y[sl["hr1"]]
        Wxi, Wf = self.view(y, "Wxi"), self.view(y, "Wf")

        # reference model (13)
        if self.reference == "filtered":
            vd = ht
        else:
            vd = ht + (self.Kd * ht1 + ht2) / self.Kp
        hr2 = -self.Kp * hr - self.Kd * hr1 + self.Kp * vd

        # control law (11), (17), (18), (20), (23)
        aleph = -(Z @ Wxi) / self.Kp
        v = aleph + vd
        Id = (J.T @ (-self.Kp * h - self.Kd * hdot + self.Kp * v)) / self.H
        eI = y[sl["I"]] - Id
        u = Z @ Wf - self.Kc * eI

        # adaptation (29): x~ = [h - h_r; h' - h_r'], x~^T P B = (h - h_r)^T P12 + (h' - h_r')^T P22
        xPB = (h - hr) @ self.PB[: self.n] + (hdot - hr1) @ self.PB[self.n :]
        dWxi = self.rate_xi * Z[:, None] * xPB
        dWf = -self.rate_f * Z[:, None] * eI
        if self.sigma_xi:
            dWxi -= (self.rate_xi * self.sigma_xi) * Wxi
        if self.sigma_f:
            dWf -= (self.rate_f * self.sigma_f) * Wf

        dy[sl["hr"]] = hr1
        dy[sl["hr1"]] = hr2
        dy[sl["Wxi"]] = dWxi.ravel()
        dy[sl["Wf"]] = dWf.ravel()
        return u, Id, hr

    def _standard(self, y, dy, z, h, hdot, J, Fext, ht, ht1, ht2):
        sl = self.slices
        WM, WC = self.view(y, "WM"), self.view(y, "WC")
        Wg, Wf = self.view(y, "Wg"), self.view(y, "Wf")

        e = h - ht
        ed = hdot - ht1
        s = ed + self.Lam * e
        v = ht1 - self.Lam * e
        a = ht2 - self.Lam * ed

        Mh, Ch = WM @ z, WC @ z
        gh, fh = Wg @ z, Wf @ z
        Fd = Mh @ a + Ch @ v + gh + Fext - self.Kd * s
        Id = (J.T @ Fd) / self.H
        eI = y[sl["I"]] - Id
        (j11, j12), (j21, j22) = J.tolist()
        s1, s2 = s.tolist()
        det = j11 * j22 - j12 * j21
        Jinv_s = np.array([j22 * s1 - j12 * s2, j11 * s2 - j21 * s1]) / det
        u = fh - self.Kc * eI - self.H * Jinv_s

        sig = self.sigma
        dWM = -self.qM * (s[:, None] * a)[:, :, None] * z
        dWC = -self.qC * (s[:, None] * v)[:, :, None] * z
        dWg = -self.qg * s[:, None] * z
        dWf = -self.qf * eI[:, None] * z
        if sig:
            dWM -= self.qM * sig * WM
            dWC -= self.qC * sig * WC
            dWg -= self.qg * sig * Wg
            dWf -= self.qf * sig * Wf
        dy[sl["WM"]] = dWM.ravel()
        dy[sl["WC"]] = dWC.ravel()
        dy[sl["Wg"]] = dWg.ravel()
        dy[sl["Wf"]] = dWf.ravel()
        return u, Id, ht  # h_r := h_t for the metrics

    def time_basis(self, t):
        """The basis as the controller uses it: Z = 1_n kron z (proposed) or z (standard)."""
        z = self.basis(t)
        return np.concatenate([z] * self.n, axis=-1) if self.kind == "proposed" else z

    def rhs_t(self, t, y, payload):
        """dy/dt at time t, computing the time signals on the spot."""
        t = float(t)
        hd, hd1, hd2 = self.desired(np.array(t))
        return self.deriv(y, self.time_basis(np.array(t)), hd, hd1, hd2, payload)[0]


# ----------------------------------------------------------------------------
# results
# ----------------------------------------------------------------------------
def _integral_metrics(model, y):
    m = model.view(y, "metrics")
    out = {name: float(m[i]) for i, name in enumerate(_METRIC_NAMES)}
    out["rms_voltage"] = math.sqrt(max(m[5], 0.0) / (model.n * model.duration))
    out["q_final"] = [float(v) for v in model.view(y, "q")]
    out["I_final"] = [float(v) for v in model.view(y, "I")]
    return out


def simulate_rk4(cfg: dict) -> dict:
    """Fixed-step classic RK4 rollout over [0, duration]; returns the metrics of docs/model.md §13."""
    model = ReferenceModel(cfg)
    dt = model.dt
    N = int(round(model.duration / dt))
    y = model.initial_state()

    # time signals on the half-step grid t = j dt / 2, j = 0..2N
    tg = 0.5 * dt * np.arange(2 * N + 1)
    Zg = model.time_basis(tg)
    Hd, Hd1, Hd2 = model.desired(tg)

    peak_u, peak_f, first_contact = 0.0, 0.0, math.inf
    deriv = model.deriv
    for k in range(N):
        pay = model.payload_active_step(k)
        j0, j1, j2 = 2 * k, 2 * k + 1, 2 * k + 2
        k1, u, f = deriv(y, Zg[j0], Hd[j0], Hd1[j0], Hd2[j0], pay)
        peak_u = max(peak_u, float(np.max(np.abs(u))))
        peak_f = max(peak_f, abs(f))
        if f > 0.0 and first_contact == math.inf:
            first_contact = k * dt
        k2 = deriv(y + 0.5 * dt * k1, Zg[j1], Hd[j1], Hd1[j1], Hd2[j1], pay)[0]
        k3 = deriv(y + 0.5 * dt * k2, Zg[j1], Hd[j1], Hd1[j1], Hd2[j1], pay)[0]
        k4 = deriv(y + dt * k3, Zg[j2], Hd[j2], Hd1[j2], Hd2[j2], pay)[0]
        y = y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    out = _integral_metrics(model, y)
    out.update(peak_voltage=peak_u, peak_force=peak_f, first_contact_time=first_contact, steps=N)
    return out


def make_ode(cfg):
    """(rhs, y0): rhs(t, y) -> dy/dt as plain numpy, payload on for t_on <= t < t_off."""
    model = ReferenceModel(cfg)

    def rhs(t, y):
        return model.rhs_t(t, y, model.t_on <= t < model.t_off)

    rhs.model = model  # exposed for introspection (state layout)
    return rhs, model.initial_state()


def simulate_solve_ivp(cfg: dict, rtol: float = 1e-6, atol: float = 1e-9) -> dict:
    """Integrate the same ODE with scipy's RK45; returns the integral metrics and nfev.

    With a payload, the integration is split at t_on and t_off (payload flag fixed
    per piece), so the adaptive solver never steps across the mass jump.
    """
    from scipy.integrate import solve_ivp

    model = ReferenceModel(cfg)
    T = model.duration
    y = model.initial_state()
    cuts = [0.0, T]
    if model.dm2 != 0.0:
        cuts = sorted({0.0, T, *(c for c in (model.t_on, model.t_off) if 0.0 < c < T)})
    nfev = 0
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        pay = model.dm2 != 0.0 and model.t_on <= 0.5 * (a + b) < model.t_off
        sol = solve_ivp(lambda t, yy, p=pay: model.rhs_t(t, yy, p), (a, b), y,
                        method="RK45", rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{a}, {b}]: {sol.message}")
        nfev += sol.nfev
        y = sol.y[:, -1]
    out = _integral_metrics(model, y)
    out["nfev"] = int(nfev)
    return out
