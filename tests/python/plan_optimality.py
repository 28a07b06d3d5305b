"""An independent check of dyad's compensation plans (tests/plan_optimality.rs).

Reads teams from a JSON file (the raw data: each compensator's apparent mass Λ, base
rotation R, grasp point p, start gains K0, envelope, weight and energy budget; the weak
partners' stiffness drops; the reference point o; the load) together with dyad's plan,
and for each team

1. decides on its own which compensators have a strictly feasible grasp stiffness
   (maximising a margin with cvxpy),
2. solves the plan's program in the grasp stiffnesses S_c of the others with cvxpy and
   Clarabel (docs/team-model.md §Compensation):

       minimise  ‖D₀ − Y‖²/s² + Σ w_c ‖Λ_c⁻¹ ΔS_c‖²/s² + Σ_{w_c = 0} ε ‖ΔS_c‖²/s²
                 [+ ρ ‖K⁻¹ (D₀ − Y) δ₀‖² / ‖K⁻¹ D δ₀‖²]
       S_c ≽ μ_c Λ_c,  S_c ≼ ω_max² Λ_c,  S_c ≼ S_max,  min ≤ (Λ_c⁻¹ S_c)_ij ≤ max,
       ½ eᵀ (S_c − S_c0) e ≤ budget,

   Y = Σ_c B_cᵀ (S_c − S_c0) B_c, B_c = blkdiag(R_c, R_c)ᵀ X(p_c, o), S_c0 = sym(Λ_c K0_c),
   D₀ = D + Σ_c B_cᵀ skew(Λ_c K0_c) B_c, s = ‖D‖_F, δ₀ = K⁻¹ W — makes that point exact
   by Newton's method on the optimality conditions (from Clarabel's point, else from
   dyad's; kept only where the result checks out as optimal to rounding, see `polish`),
   and reports its remaining deficit
   and which bounds bind (multiplier force above the binding tolerance of the
   objective's pull),
3. checks dyad's duality certificate from the same data: primal and dual feasibility,
   stationarity and the gap.

Writes one JSON result per team to stdout; the Rust driver compares.
"""

import json
import sys

import cvxpy as cp
import numpy as np
import scipy.linalg


def mat(rows):
    """A matrix from its rows, or a 6×6 one from nalgebra's serialisation (its 36 entries
    column by column)."""
    a = np.array(rows, dtype=float)
    return a.reshape((6, 6), order="F") if a.shape == (36,) else a


def bound(v, default):
    return default if v is None else float(v)


def cross(v):
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def twist_transform(p, o):
    """X(p, o) = [[I, −[p − o]×], [0, I]]."""
    x = np.eye(6)
    x[:3, 3:] = -cross(np.asarray(p) - np.asarray(o))
    return x


def sym(a):
    return 0.5 * (a + a.T)


class Compensator:
    def __init__(self, c, o):
        self.name = c["name"]
        self.lam = mat(c["apparent_mass"])
        self.lam_inv = np.linalg.inv(self.lam)
        r = mat(c["base_rotation"])
        rbar = np.zeros((6, 6))
        rbar[:3, :3] = r
        rbar[3:, 3:] = r
        self.b = rbar.T @ twist_transform(c["grasp_point"], o)
        self.k0 = mat(c["kp"])
        self.s0 = sym(self.lam @ self.k0)
        self.skew0 = self.lam @ self.k0 - self.s0
        self.kp_min = [bound(v, -np.inf) for v in c["kp_min"]]
        self.kp_max = [bound(v, np.inf) for v in c["kp_max"]]
        self.off_max = bound(c["off_diagonal_max"], np.inf)
        self.floor = max(min(self.kp_min), c["eigenvalue_floor_min"])
        self.omega = c["omega_max"]
        smax = c["grasp_stiffness_max"]
        self.smax = None if smax is None else np.diag([smax[0]] * 3 + [smax[1]] * 3)
        self.weight = float(c["weight"])
        budget = c["energy_budget"]
        self.energy = None if budget is None else (np.array(budget["pose_error"]), float(budget["budget"]))

    def entry(self, i, j):
        if i == j:
            return self.kp_min[i], self.kp_max[i]
        return -self.off_max, self.off_max

    def entry_gradient(self, i, j):
        """∂(Λ⁻¹ S)_ij / ∂S on symmetric S: sym(Λ⁻¹ e_i e_jᵀ)."""
        g = np.zeros((6, 6))
        g[:, j] = self.lam_inv[:, i]
        return sym(g)

    def constraints(self, s_var, margin=None):
        """(label, expression ≥ 0 or ≽ 0, kind) of its bounds at grasp stiffness s_var;
        with `margin` (a variable), each kept that far inside (phase I)."""
        t = 0 if margin is None else margin
        out = [("floor", s_var - self.floor * self.lam - t * np.eye(6), "psd")]
        if self.omega is not None:
            out.append(("natural_frequency", self.omega ** 2 * self.lam - s_var - t * np.eye(6), "psd"))
        if self.smax is not None:
            out.append(("grasp_stiffness", self.smax - s_var - t * np.eye(6), "psd"))
        k = self.lam_inv @ s_var
        for i in range(6):
            for j in range(6):
                lo, hi = self.entry(i, j)
                if lo == hi:
                    if margin is None:
                        out.append((("fixed", i, j), k[i, j] - lo, "eq"))
                    continue
                if np.isfinite(hi):
                    out.append((("entry", i, j, "upper"), hi - k[i, j] - t, "row"))
                if np.isfinite(lo):
                    out.append((("entry", i, j, "lower"), k[i, j] - lo - t, "row"))
        if self.energy is not None:
            e, budget = self.energy
            out.append(("energy_budget", budget - 0.5 * e @ (s_var - self.s0) @ e - t, "row"))
        return out


def cvx_constraints(items):
    cons = []
    for _, expr, kind in items:
        if kind == "psd":
            cons.append(expr >> 0)
        elif kind == "eq":
            cons.append(expr == 0)
        else:
            cons.append(expr >= 0)
    return cons


SOLVER = dict(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=400)


def strictly_feasible(c):
    """Whether some symmetric S keeps every bound of `c` with a margin (its fixed entries
    exactly): max t ≤ 1 over them, t* > 10⁻⁶ (N/m and 1/s² scale)."""
    s = cp.Variable((6, 6), symmetric=True)
    t = cp.Variable()
    fixed = [item for item in c.constraints(s) if item[2] == "eq"]
    cons = cvx_constraints(c.constraints(s, margin=t)) + cvx_constraints(fixed) + [t <= 1.0]
    prob = cp.Problem(cp.Maximize(t - 1e-9 * cp.sum_squares(s - c.s0) / (1.0 + np.linalg.norm(c.s0)) ** 2), cons)
    try:
        prob.solve(**SOLVER)
    except cp.error.SolverError:
        return False
    return bool(prob.status in ("optimal", "optimal_inaccurate") and t.value is not None and t.value > 1e-6)


def objective_parts(case, comps, planned):
    o = np.array(case["reference_point"])
    d = sum(twist_transform(dr["grasp_point"], o).T @ mat(dr["drop"]) @ twist_transform(dr["grasp_point"], o)
            for dr in case["drops"]) if case["drops"] else np.zeros((6, 6))
    s = np.linalg.norm(d) or 1.0
    d0 = d + sum(comps[i].b.T @ comps[i].skew0 @ comps[i].b for i in planned)
    load = case["load"]
    dev = None
    if load is not None:
        k_inv = np.linalg.inv(mat(load["team_stiffness"]))
        delta0 = k_inv @ np.array(load["wrench"])
        ref = np.sum((k_inv @ d @ delta0) ** 2)
        if ref > 0:
            dev = (k_inv, delta0, case["deviation_weight"] / ref)
    return d, d0, s, dev


def gradient(case, comps, planned, s_of, d0, s, dev):
    """∂f/∂S_c (symmetric) for every planned c at grasp stiffnesses s_of[c]."""
    y = sum(comps[i].b.T @ (s_of[i] - comps[i].s0) @ comps[i].b for i in planned)
    r = d0 - y
    # ∂f/∂r; r = D₀ − Y and Y = Σ B_cᵀ ΔS_c B_c, so ∂f/∂S_c = −sym(B_c ∂f/∂r B_cᵀ).
    df_dr = 2.0 * r / s ** 2
    if dev is not None:
        k_inv, delta0, w = dev
        df_dr = df_dr + 2.0 * w * np.outer(k_inv.T @ (k_inv @ r @ delta0), delta0)
    out = {}
    for i in planned:
        c = comps[i]
        ds = s_of[i] - c.s0
        g = -sym(c.b @ df_dr @ c.b.T)
        if c.weight > 0:
            g = g + 2.0 * c.weight * sym(c.lam_inv @ c.lam_inv @ ds) / s ** 2
        else:
            g = g + 2.0 * case["tie_break"] * ds / s ** 2
        out[i] = g
    return out


def objective_value(case, comps, planned, s_of, d0, s, dev):
    y = sum((comps[i].b.T @ (s_of[i] - comps[i].s0) @ comps[i].b for i in planned), np.zeros((6, 6)))
    r = d0 - y
    f = np.sum(r ** 2) / s ** 2
    if dev is not None:
        k_inv, delta0, w = dev
        f += w * np.sum((k_inv @ r @ delta0) ** 2)
    for i in planned:
        c = comps[i]
        ds = s_of[i] - c.s0
        f += (c.weight * np.sum((c.lam_inv @ ds) ** 2) if c.weight > 0 else case["tie_break"] * np.sum(ds ** 2)) / s ** 2
    return f


def force(c, label, dual):
    """The binding rule's measure of a multiplier."""
    if isinstance(label, str):
        if label == "energy_budget":
            return abs(dual) * 0.5 * np.sum(c.energy[0] ** 2)
        return np.linalg.norm(dual)
    return abs(dual) * np.linalg.norm(c.entry_gradient(label[1], label[2]))


def key(name, label):
    """The comparison key of a bound other than the fixed entries, as text."""
    if isinstance(label, str):
        return f"{name}/{label}"
    return f"{name}/entry/{label[1]}/{label[2]}/{label[3]}"


# Clarabel's settings tried in turn when a solve ends inaccurate: on some of these
# programs (tie-break weights of 1e-12 next to O(1) ones) it stalls short of 1e-10 with
# an objective up to 1e-7 above dyad's; a smaller static regularisation with more
# iterative refinement, or shorter steps, gets further. The lowest objective is kept.
RETRIES = [
    dict(static_regularization_constant=1e-12, iterative_refinement_reltol=1e-16,
         iterative_refinement_abstol=1e-16, iterative_refinement_max_iter=100,
         iterative_refinement_stop_ratio=1.0),
    dict(max_step_fraction=0.9),
    dict(max_step_fraction=0.9, static_regularization_constant=1e-12),
]


def best_solve(prob, deltas, cons):
    """(status, the variables' values, the constraints' duals) of the lowest objective
    over SOLVER and, while it ends inaccurate, RETRIES; None if none solved."""
    best = None
    for extra in [{}] + RETRIES:
        try:
            prob.solve(**SOLVER, **extra)
        except cp.error.SolverError:
            continue
        if prob.status not in ("optimal", "optimal_inaccurate"):
            continue
        if best is None or prob.value < best[0]:
            values = {i: v.value.copy() for i, v in deltas.items()}
            duals = [np.array(c.dual_value, dtype=float) for c in cons]
            best = (prob.value, prob.status, values, duals)
        if prob.status == "optimal":
            break
    return None if best is None else best[1:]


# ---------------------------------------------------------------------------------------
# Polish: Clarabel's point made exact by Newton's method on the optimality conditions.
#
# An interior point stops a tolerance short of the optimum, and where strict
# complementarity fails the remaining deficit's error goes as √gap: Clarabel's 1e-10 is
# not 1e-6 ‖D‖ on these programs (‖r − r*‖²/s² ≤ f − f*, r the remaining deficit).
# From its point, Newton's method on the optimality conditions with the complementarity
# held at zero — stationarity, M_j U_j + U_j M_j = 0 for each cone's slack M_j and
# multiplier U_j, s_i z_i = 0 for each row, the fixed entries — converges to the optimum
# (quadratically where complementarity is strict). Its point is kept only if it checks
# out as optimal on its own: M_j ≽ 0 and rows ≥ 0, U_j ≽ 0 and z_i ≥ 0, stationarity,
# and a duality gap Σ⟨M_j, U_j⟩ + Σ s_i z_i that bounds f − f* below POLISH_GAP.
# Where it does not, Newton's method starts again from dyad's point (`solve` says why
# that is sound); where nothing checks out, Clarabel's point stays, and the result says
# it was not polished.

SQRT2 = np.sqrt(2.0)


def svec(m):
    """The upper triangle of symmetric m, off-diagonals × √2 (an isometry)."""
    r = m.shape[0]
    return np.array([m[i, j] * (1.0 if i == j else SQRT2) for i in range(r) for j in range(i, r)])


def smat(v, r=6):
    m = np.zeros((r, r))
    k = 0
    for i in range(r):
        for j in range(i, r):
            m[i, j] = m[j, i] = v[k] if i == j else v[k] / SQRT2
            k += 1
    return m


BASIS = [smat(np.eye(21)[k]) for k in range(21)]

POLISH_STEPS = 8
# Singular values below this (relative, after equilibration) are not stepped along.
POLISH_RANK = 1e-14
# Relative violations a polished point may keep: primal (of ‖S‖), dual and stationarity
# (of the objective's pull), and the gap, which bounds f − f* (so ‖r − r*‖ ≤ √gap s).
POLISH_PRIMAL = 1e-12
POLISH_DUAL = 1e-9
POLISH_GAP = 1e-14
# A slack this small (relative, at a polished point) is zero.
NULL_SLACK = 1e-10


class Item:
    """One constraint of one compensator, affine in its coordinates x (21: svec of ΔS/s)."""

    def __init__(self, k, label, kind, v0, dv, s):
        self.k, self.label, self.kind = k, label, kind
        self.v0 = np.asarray(v0, dtype=float)
        self.dv = [np.asarray(v, dtype=float) for v in dv]
        # ∂ item / ∂x: a 21 × 21 block (svec of each column's matrix) for a cone, a row
        # of 21 for a row.
        self.jac = np.column_stack([svec(v) for v in self.dv]) if kind == "psd" else np.array([float(v) for v in self.dv])
        # ‖∂ item / ∂S‖ (S in N/m) of a row: its value as a distance in S, its multiplier
        # as a force (as `force` measures it).
        self.size = 1.0 if kind == "psd" else (np.linalg.norm(self.jac) / s or 1.0)

    def value(self, x):
        xs = x[21 * self.k:21 * self.k + 21]
        if self.kind == "psd":
            return sym(self.v0 + sum(xs[b] * self.dv[b] for b in range(21)))
        return float(self.v0) + float(self.jac @ xs)


def lyapunov(m):
    """dU ↦ svec(M dU + dU M) as a 21 × 21 matrix."""
    return np.column_stack([svec(m @ b + b @ m) for b in BASIS])


def equilibrated_solve(a, b):
    """A least-squares solution of a x = b after scaling a's rows and columns to unit size
    (Ruiz): its unknowns and equations are in N/m, 1/s², J and the objective's units."""
    rows, cols = np.ones(a.shape[0]), np.ones(a.shape[1])
    m = a.copy()
    for _ in range(8):
        r = np.sqrt(np.abs(m).max(axis=1))
        c = np.sqrt(np.abs(m).max(axis=0))
        r[r == 0] = 1.0
        c[c == 0] = 1.0
        m = m / r[:, None] / c[None, :]
        rows, cols = rows / r, cols / c
    y = scipy.linalg.lstsq(m, rows * b, lapack_driver="gelsy", cond=POLISH_RANK)[0]
    return cols * y


class Affine:
    """The program in coordinates x (21 per planned compensator: svec of ΔS_c/s): the
    objective's gradient q at x = 0 and Hessian, each constraint as an `Item`, the
    objective's pull and the size of S (N/m) the relative figures are taken against."""

    def __init__(self, case, comps, planned):
        d, d0, s, dev = objective_parts(case, comps, planned)
        self.comps, self.planned, self.s = comps, planned, s
        self.n = n = 21 * len(planned)

        def grad(x):
            g = gradient(case, comps, planned, self.stiffnesses(x), d0, s, dev)
            return np.concatenate([s * svec(g[c]) for c in planned])

        self.q = grad(np.zeros(n))
        self.hess = sym(np.column_stack([grad(np.eye(n)[k]) - self.q for k in range(n)]))
        start = {c: comps[c].s0 for c in planned}
        self.pull = max(np.linalg.norm(g) for g in gradient(case, comps, planned, start, d0, s, dev).values())
        self.s_ref = max(max(np.linalg.norm(comps[c].s0) for c in planned), s)
        self.items = []
        for k, c in enumerate(planned):
            base = comps[c].constraints(comps[c].s0)
            moved = [comps[c].constraints(comps[c].s0 + s * b) for b in BASIS]
            for t, (label, v0, kind) in enumerate(base):
                self.items.append(Item(k, label, kind, v0, [moved[b][t][1] - np.asarray(v0) for b in range(21)], s))

    def stiffnesses(self, x):
        return {c: self.comps[c].s0 + self.s * smat(x[21 * k:21 * k + 21]) for k, c in enumerate(self.planned)}

    def coordinates(self, s_of):
        return np.concatenate([svec((s_of[c] - self.comps[c].s0) / self.s) for c in self.planned])


def multipliers_at(a, s_of):
    """Multipliers (in item order) that make the optimum `s_of` stationary, found on
    their own: dual feasible and complementary — a cone's U = Q Φ Qᵀ, Φ ≽ 0, on its
    slack's null space Q, a row's z ≥ 0 only where its slack is zero, the fixed entries'
    free — by Clarabel minimising the stationarity residual, then that residual removed
    by a least-norm correction. None unless they check out within POLISH_DUAL. `a`: the
    program (`Affine`)."""
    x = a.coordinates(s_of)
    grad = a.hess @ x + a.q
    # Each multiplier's parameters, as columns of the linear map to ∇f it must balance.
    columns, params = [], []
    for item in a.items:
        value = item.value(x)
        cols = slice(21 * item.k, 21 * item.k + 21)
        if item.kind == "psd":
            w, vecs = np.linalg.eigh(value)
            qf = vecs[:, w <= NULL_SLACK * a.s_ref]
            r = qf.shape[1]
            block = []
            for e in range(r * (r + 1) // 2):
                col = np.zeros(a.n)
                col[cols] = item.jac.T @ svec(qf @ smat(np.eye(r * (r + 1) // 2)[e], r) @ qf.T)
                block.append(col)
            params.append(("psd", qf, len(columns), r))
            columns.extend(block)
        elif item.kind == "eq" or value / item.size / a.s_ref <= NULL_SLACK:
            col = np.zeros(a.n)
            col[cols] = item.jac
            params.append((item.kind, item.size, len(columns), 1))
            columns.append(col)
        else:
            params.append(None)
    lmap = np.array(columns).T.reshape(a.n, len(columns))
    scale = a.s * a.pull
    pieces = []
    for par in params:
        if par is None:
            continue
        kind, _, at, r = par
        if kind == "psd":
            phi = cp.Variable((r, r), PSD=True) if r else None
            pieces.append(svec_expression(phi, r) if r else None)
        else:
            z = cp.Variable() if kind == "eq" else cp.Variable(nonneg=True)
            pieces.append(cp.reshape(z, (1,), order="C"))
    pieces = [p for p in pieces if p is not None]
    if not pieces:
        return [np.zeros((6, 6)) if item.kind == "psd" else 0.0 for item in a.items]
    vector = cp.hstack(pieces)
    prob = cp.Problem(cp.Minimize(cp.norm((grad - lmap @ vector) / scale)))
    try:
        prob.solve(**SOLVER)
    except cp.error.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    p = np.asarray(vector.value, dtype=float)
    p = p + np.linalg.lstsq(lmap, grad - lmap @ p, rcond=None)[0]
    if np.linalg.norm(grad - lmap @ p) / scale > POLISH_DUAL:
        return None
    out = []
    for item, par in zip(a.items, params):
        if par is None:
            out.append(np.zeros((6, 6)) if item.kind == "psd" else 0.0)
            continue
        kind, extra, at, r = par
        if kind == "psd":
            phi = smat(p[at:at + r * (r + 1) // 2], r)
            if r and np.linalg.eigvalsh(phi).min() < -POLISH_DUAL * a.pull:
                return None
            out.append(extra @ phi @ extra.T if r else np.zeros((6, 6)))
        else:
            if kind != "eq" and p[at] * extra < -POLISH_DUAL * a.pull:
                return None
            out.append(float(p[at]))
    return out


def svec_expression(phi, r):
    """svec of an r × r cvxpy matrix variable, in `svec`'s order."""
    return cp.hstack([phi[i, j] * (1.0 if i == j else SQRT2) for i in range(r) for j in range(i, r)])


def polish(a, deltas, duals):
    """(grasp stiffnesses, multipliers per item, figures) at the optimum Newton's method
    reaches on the program `a` (`Affine`) from the point `deltas` (ΔS_c/s) and
    multipliers `duals` (in item order), or None if it does not check out."""
    if not a.pull > 0:
        return None
    n, q, hess, items, pull, s_ref, s, planned = a.n, a.q, a.hess, a.items, a.pull, a.s_ref, a.s, a.planned
    stiffnesses = a.stiffnesses
    # Unknowns: x, then each item's multiplier (svec of U_j for a cone, z for a row).
    offsets, at = [], n
    for item in items:
        offsets.append(at)
        at += 21 if item.kind == "psd" else 1
    size = at
    v = np.zeros(size)
    v[:n] = np.concatenate([svec(deltas[c]) for c in planned])
    for item, o, dual in zip(items, offsets, duals):
        v[o:o + (21 if item.kind == "psd" else 1)] = svec(sym(np.asarray(dual, dtype=float))) if item.kind == "psd" else float(dual)

    def residual_and_jacobian(v):
        x = v[:n]
        res = np.zeros(size)
        jac = np.zeros((size, size))
        res[:n] = hess @ x + q
        jac[:n, :n] = hess
        for item, o in zip(items, offsets):
            cols = slice(21 * item.k, 21 * item.k + 21)
            if item.kind == "psd":
                u_vec = v[o:o + 21]
                res[cols] -= item.jac.T @ u_vec
                jac[cols, o:o + 21] -= item.jac.T
                m, u = item.value(x), smat(u_vec)
                res[o:o + 21] = svec(m @ u + u @ m)
                jac[o:o + 21, o:o + 21] = lyapunov(m)
                jac[o:o + 21, cols] = np.column_stack([svec(dv @ u + u @ dv) for dv in item.dv])
            else:
                z = v[o]
                res[cols] -= item.jac * z
                jac[cols, o] -= item.jac
                value = item.value(x)
                if item.kind == "eq":
                    res[o] = value
                    jac[o, cols] = item.jac
                else:
                    res[o] = value * z
                    jac[o, cols] = item.jac * z
                    jac[o, o] = value
        return res, jac

    def check(v):
        """The optimality conditions at v, on their own: (ok, figures, multipliers)."""
        x = v[:n]
        primal = dual = gap = 0.0
        stationarity = hess @ x + q
        multipliers = []
        for item, o in zip(items, offsets):
            cols = slice(21 * item.k, 21 * item.k + 21)
            value = item.value(x)
            if item.kind == "psd":
                u = smat(v[o:o + 21])
                stationarity[cols] -= item.jac.T @ v[o:o + 21]
                primal = max(primal, -np.linalg.eigvalsh(value).min() / s_ref)
                dual = max(dual, -np.linalg.eigvalsh(u).min() / pull)
                gap += np.sum(value * u)
                multipliers.append(u)
            else:
                z = v[o]
                stationarity[cols] -= item.jac * z
                if item.kind == "eq":
                    primal = max(primal, abs(value) / item.size / s_ref)
                else:
                    primal = max(primal, -value / item.size / s_ref)
                    dual = max(dual, -z * item.size / pull)
                    gap += value * z
                multipliers.append(z)
        figures = {"primal": primal, "dual": dual, "stationarity": np.linalg.norm(stationarity) / (s * pull),
                   "gap": abs(gap), "steps": steps}
        ok = primal <= POLISH_PRIMAL and dual <= POLISH_DUAL and figures["stationarity"] <= POLISH_DUAL and abs(gap) <= POLISH_GAP
        return ok, figures, multipliers

    steps = 0
    for steps in range(1, POLISH_STEPS + 1):
        res, jac = residual_and_jacobian(v)
        v = v + equilibrated_solve(jac, -res)
        ok, figures, multipliers = check(v)
        if ok:
            return stiffnesses(v[:n]), multipliers, figures
    return None, None, figures


def solve(case, comps, planned):
    d, d0, s, dev = objective_parts(case, comps, planned)
    deltas = {i: cp.Variable((6, 6), symmetric=True) for i in planned}
    s_var = {i: comps[i].s0 + s * deltas[i] for i in planned}
    y = sum((comps[i].b.T @ deltas[i] @ comps[i].b for i in planned), np.zeros((6, 6)))
    r = d0 / s - y
    f = cp.sum_squares(r)
    if dev is not None:
        k_inv, delta0, w = dev
        f = f + w * s ** 2 * cp.sum_squares(k_inv @ r @ delta0)
    for i in planned:
        c = comps[i]
        f = f + (c.weight * cp.sum_squares(c.lam_inv @ deltas[i]) if c.weight > 0 else case["tie_break"] * cp.sum_squares(deltas[i]))
    items = {i: comps[i].constraints(s_var[i]) for i in planned}
    cons = {i: cvx_constraints(items[i]) for i in planned}
    prob = cp.Problem(cp.Minimize(f), [k for i in planned for k in cons[i]])
    best = best_solve(prob, deltas, [k for i in planned for k in cons[i]])
    if best is None:
        return {"status": prob.status}
    status, values, duals = best
    s_of = {i: comps[i].s0 + s * values[i] for i in planned}
    program = Affine(case, comps, planned)
    polished_s, polished_duals, polish_figures = polish(program, values, duals) or (None, None, None)
    polished = "clarabel" if polished_s is not None else None
    if polished:
        s_of, duals = polished_s, polished_duals
    else:
        # The remaining deficit at the optimum is unique (‖r − r*‖²/s² ≤ f − f*), so
        # any point that checks out as optimal gives it: Newton's method from dyad's
        # point, checked the same way. With Clarabel's multipliers first: where they are
        # not unique, Newton's least-norm steps keep the start's choice, and the binding
        # bounds are to be the reference's, not dyad's. Only if that fails dyad's own
        # multipliers, and then only the remaining deficit is taken, the binding bounds
        # from multipliers Clarabel finds at that optimum (`multipliers_at`).
        dyad_deltas, dyad_duals = dyad_start(case, comps, planned)
        mixed, mixed_duals, figures = polish(program, dyad_deltas, duals) or (None, None, None)
        if mixed is not None:
            s_of, duals, polished, polish_figures = mixed, mixed_duals, "dyad-clarabel", figures
        else:
            from_dyad, _, figures = polish(program, dyad_deltas, dyad_duals) or (None, None, None)
            if from_dyad is not None:
                s_of, polished, polish_figures = from_dyad, "dyad", figures
                # The multipliers at that optimum, found on their own.
                found = multipliers_at(program, s_of)
                if found is not None:
                    duals, polished = found, "dyad-multipliers"
    dual_of = iter(duals)
    remaining = d - sum((comps[i].b.T @ (s_of[i] - comps[i].lam @ comps[i].k0) @ comps[i].b for i in planned), np.zeros((6, 6)))
    pull = program.pull
    forces = []
    for i in planned:
        # A compensator's fixed entries as one bound: their resultant on S (each one's
        # multiplier is not unique when the equalities are dependent; their sum is).
        fixed = np.zeros((6, 6))
        for (label, _, kind), _con in zip(items[i], cons[i]):
            dual = next(dual_of)
            if kind == "eq":
                fixed += float(dual) * comps[i].entry_gradient(label[1], label[2])
            else:
                forces.append((key(comps[i].name, label), force(comps[i], label, dual)))
        if any(kind == "eq" for _, _, kind in items[i]):
            forces.append((f"{comps[i].name}/fixed", np.linalg.norm(fixed)))
    threshold = case["binding_tolerance"] * max([pull] + [v for _, v in forces])
    binding = sorted({k for k, v in forces if v > threshold})
    return {
        "status": status,
        "polished": polished,
        "polish": polish_figures,
        "remaining_deficit": remaining.tolist(),
        "binding": binding,
        # The weakest multiplier counted binding and the strongest not, against the
        # threshold: how clear-cut the binding set is.
        "binding_margin": [
            min([v for _, v in forces if v > threshold], default=np.inf) / threshold if threshold > 0 else None,
            max([v for _, v in forces if v <= threshold], default=0.0) / threshold if threshold > 0 else None,
        ],
        "objective": objective_value(case, comps, planned, s_of, d0, s, dev),
    }


def dyad_start(case, comps, planned):
    """dyad's plan as a starting point for `polish`: (ΔS_c/s per planned compensator, its
    certificate's multipliers in the order of `Compensator.constraints`, in the signs of
    cvxpy's duals)."""
    cert = case["dyad"]["certificate"]["compensators"]
    s = objective_parts(case, comps, planned)[2]
    deltas, duals = {}, []
    for i in planned:
        c, cc = comps[i], cert[i]
        deltas[i] = (sym(c.lam @ mat(case["dyad"]["new_kp"][i])) - c.s0) / s
        upper, lower = mat(cc["entry_upper"]), mat(cc["entry_lower"])
        for label, _, kind in c.constraints(c.s0):
            if kind == "psd":
                name = {"floor": "floor", "natural_frequency": "natural_frequency",
                        "grasp_stiffness": "grasp_stiffness_max"}[label]
                duals.append(mat(cc[name]["dual"]))
            elif label == "energy_budget":
                duals.append(cc["energy_budget"]["multiplier"] if cc["energy_budget"] else 0.0)
            elif kind == "eq":
                duals.append(lower[label[1], label[2]] - upper[label[1], label[2]])
            else:
                duals.append((upper if label[3] == "upper" else lower)[label[1], label[2]])
    return deltas, duals


def check_certificate(case, comps, planned):
    """dyad's certificate against the problem data: the worst relative violation of
    primal feasibility, dual feasibility, stationarity and the gap."""
    cert = case["dyad"]["certificate"]
    d, d0, s, dev = objective_parts(case, comps, planned)
    s_of = {i: sym(comps[i].lam @ mat(case["dyad"]["new_kp"][i])) for i in planned}
    grads = gradient(case, comps, planned, s_of, d0, s, dev)
    start = {i: comps[i].s0 for i in planned}
    pull = max((np.linalg.norm(g) for g in gradient(case, comps, planned, start, d0, s, dev).values()), default=0.0)
    scale_pull = max(pull, 1e-300)
    primal = dual = stationarity = 0.0
    gap = 0.0
    for i in planned:
        c = comps[i]
        cc = cert["compensators"][i]
        sc = s_of[i]
        k = mat(case["dyad"]["new_kp"][i])
        size = np.linalg.norm(sc)
        residual = grads[i].copy()
        cones = [("floor", sc - c.floor * c.lam, cc["floor"], -1.0)]
        if c.omega is not None:
            cones.append(("natural_frequency", c.omega ** 2 * c.lam - sc, cc["natural_frequency"], 1.0))
        if c.smax is not None:
            cones.append(("grasp_stiffness", c.smax - sc, cc["grasp_stiffness_max"], 1.0))
        for _, slack, cone, sign in cones:
            u = mat(cone["dual"])
            primal = max(primal, -np.linalg.eigvalsh(slack).min() / size)
            dual = max(dual, -np.linalg.eigvalsh(sym(u)).min() / scale_pull)
            residual += sign * u
            gap += np.sum(u * slack)
        upper, lower = mat(cc["entry_upper"]), mat(cc["entry_lower"])
        for i_ in range(6):
            for j in range(6):
                lo, hi = c.entry(i_, j)
                if np.isfinite(hi):
                    primal = max(primal, (k[i_, j] - hi) / (1.0 + abs(hi)))
                    gap += upper[i_, j] * (hi - k[i_, j])
                if np.isfinite(lo):
                    primal = max(primal, (lo - k[i_, j]) / (1.0 + abs(lo)))
                    gap += lower[i_, j] * (k[i_, j] - lo)
                dual = max(dual, -min(upper[i_, j], lower[i_, j]) * np.linalg.norm(c.entry_gradient(i_, j)) / scale_pull)
                residual += (upper[i_, j] - lower[i_, j]) * c.entry_gradient(i_, j)
        if c.energy is not None and cc["energy_budget"] is not None:
            e, budget = c.energy
            eta = cc["energy_budget"]["multiplier"]
            slack = budget - 0.5 * e @ (sc - c.s0) @ e
            primal = max(primal, -slack / (1.0 + budget))
            dual = max(dual, -eta)
            residual += eta * 0.5 * np.outer(e, e)
            gap += eta * slack
        elif c.energy is not None:
            e, budget = c.energy
            primal = max(primal, (0.5 * e @ (sc - c.s0) @ e - budget) / (1.0 + budget))
        residual += mat(cc["internal_wrench"])
        stationarity = max(stationarity, np.linalg.norm(residual) / scale_pull)
    f = objective_value(case, comps, planned, s_of, d0, s, dev)
    return {"primal": primal, "dual": dual, "stationarity": stationarity, "gap": abs(gap) / (1.0 + abs(f)), "objective": f}


def finite(v):
    """`v` with every non-finite number as null (JSON has no infinity)."""
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def main():
    with open(sys.argv[1]) as fh:
        cases = json.load(fh)["cases"]
    for case in cases:
        o = case["reference_point"]
        comps = [Compensator(c, o) for c in case["compensators"]]
        feasible = [strictly_feasible(c) for c in comps]
        planned = [i for i, ok in enumerate(feasible) if ok]
        result = {"id": case["id"], "feasible": feasible}
        result.update(solve(case, comps, planned) if planned else {
            "status": "optimal",
            "polished": "nothing planned",
            "remaining_deficit": objective_parts(case, comps, planned)[0].tolist(),
            "binding": [],
            "binding_margin": [None, None],
            "objective": None,
        })
        dyad_planned = [i for i, c in enumerate(case["dyad"]["certificate"]["compensators"]) if c["planned"]]
        result["certificate"] = check_certificate(case, comps, dyad_planned)
        print(json.dumps(finite(result), allow_nan=False), flush=True)


if __name__ == "__main__":
    main()
