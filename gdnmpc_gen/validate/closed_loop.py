"""The closed-loop check: the generated controller on the exact plant (cvodes), against
doing nothing and against the NMPC reference."""

from __future__ import annotations
import math
import time
import numpy as np
from .constraints import penalty as con_penalty, violations as con_violations
from .limits import bound_figures, input_bounds
from .nmpc import NMPC, tracking_cost
from ..conditioning import chain_factor
from .reference import TrackingShooter, plant_grid_integrator, plant_integrator
from .budget import CheckTimedOut, cut_short
from .context import (Context, DIVERGED, TAIL, is_newton, result)


MISS = 1e6                   # newton_tpbvp: CasADi's |res| at the generated lam0 above MISS x its trust bound: not a solution


REFERENCE_SEGMENTS = 16      # newton_tpbvp: CasADi's multiple shooting uses at most this many segments


AGREEMENT_NEWTON_POINTS = 3  # algorithm newton: cold starts (C) at this many sample points,


AGREEMENT_NEWTON_STEPS = 2   # then this many warm steps compared between C and Python at each


def copy_controller_state(c_struct, py_ctrl) -> None:
    """Give the Python Controller the C controller's state: every field of the C struct
    the Python object also has, reshaped to Python's shape (the struct's fields are the
    documented controller state, docs/api.md)."""
    for name, _ in c_struct._fields_:
        if not hasattr(py_ctrl, name):
            continue
        v = getattr(c_struct, name)
        old = getattr(py_ctrl, name)
        if isinstance(old, (int, np.integer)) and not isinstance(old, bool):
            setattr(py_ctrl, name, int(v))
        elif isinstance(old, (float, np.floating)):
            setattr(py_ctrl, name, float(v))
        elif isinstance(old, np.ndarray):
            setattr(py_ctrl, name, np.array(list(v) if not isinstance(v, (int, float)) else [v],
                                            dtype=float).reshape(old.shape))


def newton_chain(py) -> float:
    """sqrt(K (M+1)) of the generated module's settings (conditioning.chain_factor, the
    self-test's own)."""
    return chain_factor(py.INTERVALS, py.SERIES_ORDER)


def newton_jacobian_cond(ctx: Context, x0, r, lam0, u_ref) -> float:
    """cond(J), J = d res / d lam0 of the tracking TPBVP from x0 to r at lam0 (CasADi,
    cvodes sensitivities on the truncated model, the spec's horizon, terminal and input box):
    the factor by which a Newton solve amplifies rounding. inf if singular. cvodes at 1e-10
    (a scale factor needs two digits; 4x faster than the 1e-13 of the solution checks); nan
    where cvodes gives up (CV_TOO_MUCH_WORK, a flow that leaves the finite numbers): the
    caller then does not judge the step. Without the box the flow of a boxed spec is not the
    generated one (u* unclipped: GRAMPC's crane, R = 0.05, escaped in finite time and cvodes
    spent minutes before giving up)."""
    py = ctx.py
    sh = TrackingShooter(ctx.trunc, r, u_ref, str(py.TERMINAL), abstol=1e-10, reltol=1e-10,
                         u_min=getattr(py, "U_MIN", None), u_max=getattr(py, "U_MAX", None),
                         max_num_steps=100000, penalty=con_penalty(ctx.model))
    try:
        zf, J = sh.flow(np.asarray(x0, float), np.asarray(lam0, float), float(py.HORIZON), True)
    except RuntimeError:
        return math.nan
    if not (np.all(np.isfinite(zf)) and np.all(np.isfinite(J))):
        return math.nan
    _, dres = sh.residual(zf)
    n = ctx.exact.n
    with np.errstate(all="ignore"):
        cond = float(np.linalg.cond(dres @ J[:, n:]))
    return cond if math.isfinite(cond) else math.inf


def _stats(ctx: Context, P, xs, us, refs, urefs) -> dict:
    """Error and cost figures of one closed-loop run (xs has len(us) + 1 rows)."""
    k = len(us)
    d = xs[:k + 1] - refs[:k + 1]
    # |e|_Q = sqrt(e'Qe): the user's weights say which errors matter and how they compare
    # across units (a pendulum trades angle for rate; an inf-norm would call that growth)
    e = np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", d, ctx.exact.Q, d), 0.0))
    w = max(1, int(math.ceil(TAIL * k)))
    head, tail = (e[:w], e[-w:]) if k else (e, e)
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    J = (tracking_cost(ctx.exact.Q, ctx.exact.R, P, ctx.Ts, xs[:k + 1], refs[:k + 1], us, urefs[:k])
         if k else math.inf)
    d = xs[1:k + 1] - refs[1:k + 1]
    E = ctx.Ts * float(np.sum(np.einsum("ki,ij,kj->k", d, ctx.exact.Q, d))) if k else math.inf
    return {"start_error": float(e[0]), "error_cost": E if math.isfinite(E) else math.inf,
            "peak_error": float(np.max(e)) if k else math.inf,
            "tail_error": float(np.max(tail)) if k else math.inf,
            "head_rms": rms(head), "tail_rms": rms(tail),
            "final_error": float(e[-1]), "cost": float(J) if math.isfinite(J) else math.inf,
            "mae": np.mean(np.abs(xs[1:k + 1] - refs[1:k + 1]), axis=0) if k else None}


STEP_CODES = {1: "not converged (the residual after the sample's iterations is above "
                 "controller.residual_tolerance)",
              -1: "bad input", -2: "non-finite result", -3: "singular Newton system"}


class _Ours:
    """The generated controller in the closed loop. Algorithm newton: the generated C
    through ctypes when it built (a black box: cbuild.CModule on the compiled library),
    else the Python module; Algorithms 1-3: the Python module (fast enough, and `agreement`
    holds C to it). With a time-varying reference and `controller_step_preview` in the
    library, the preview form is driven with the reference at the INTERVALS + 1 nodes
    t + j HORIZON / INTERVALS; otherwise `step` with x_ref(t).

    step(k, x) -> (code, u): 0 converged, 1 not converged (u usable, the state advanced:
    the contract of issue 16), < 0 failure (no input)."""

    def __init__(self, ctx: Context, lam0, track, Ts: float):
        self.ctx, self.lam0, self.track, self.Ts = ctx, lam0, track, Ts
        py = ctx.py
        self.newton = is_newton(py)
        c = ctx.loop_c if ctx.loop_c is not None else ctx.c
        self.c = c if self.newton else None
        self.backend = "C (ctypes)" if self.c is not None else "Python"
        self.preview = False
        if self.newton and getattr(track, "varying", False):
            if self.c is not None:
                self.preview = hasattr(self.c.lib, f"{self.c.name}_controller_step_preview")
            else:
                self.preview = hasattr(py, "_controller_step_preview") and str(getattr(py, "SHOOTING", "single")) == "single"
        if self.preview:
            self.K = int(py.INTERVALS)
            self.offsets = float(py.HORIZON) * np.arange(self.K + 1) / self.K
        self.residuals: list[float] = []
        self.iterations: list[int] = []
        self.line_search: list[int] = []
        self.u_refs = None

    def drive_u_ref(self, steps: int, bounds) -> None:
        """The preview form's input reference: the controller's u_ref field (tunable, constant
        over the horizon) set before every step to the mean over [t, t + HORIZON] of the
        reference's feed-forward (clipped to the box), as the NMPC baseline tracks the
        feed-forward; with the spec's constant u_ref a moving reference is tracked with a bias
        (the pendulum's swing held towards its 0.3 rad torque: error ratio 0.45, not 0.07)."""
        if not self.preview:
            return
        w = max(1, int(round(float(self.ctx.py.HORIZON) / self.Ts)))
        _, uff = self.track.sample(self.Ts * np.arange(steps + w + 1))
        c = np.vstack([np.zeros((1, uff.shape[1])), np.cumsum(uff, axis=0)])
        mean = (c[w + 1:w + 1 + steps] - c[:steps]) / (w + 1)
        self.u_refs = mean if bounds is None else np.clip(mean, bounds[0], bounds[1])

    def form(self) -> str:
        if not self.newton:
            return "step(x, x_ref(t))"
        if self.preview:
            return (f"step_preview: x_ref at the {self.K + 1} nodes t + j HORIZON / {self.K}"
                    + ("; u_ref the feed-forward's mean over the horizon" if self.u_refs is not None else ""))
        if getattr(self.track, "varying", False):
            return "step(x, x_ref(t)) (no controller_step_preview in this build)"
        return "step(x, x_ref)"

    def start(self) -> None:
        self.residuals, self.iterations, self.line_search = [], [], []
        if self.c is not None:
            self.cc = self.c.controller()
            rc = self.c.controller_init(self.cc, self.lam0)
            if rc == 0 and self.ctx.loop_parameters is not None:
                rc = self.c.controller_set_parameters(self.cc, self.ctx.loop_parameters)
            if rc != 0:
                raise RuntimeError(f"controller_init / controller_set_parameters returned {rc}")
        else:
            self.ctrl = self.ctx.py.Controller(self.lam0)

    def _ref(self, k: int, refs):
        if self.preview:
            return self.track.positions(k * self.Ts + self.offsets)
        return refs[k]

    def step(self, k: int, x, refs):
        r = self._ref(k, refs)
        if self.u_refs is not None:
            target = self.cc if self.c is not None else self.ctrl
            if self.c is not None:
                for j, v in enumerate(self.u_refs[k]):
                    target.u_ref[j] = float(v)
            else:
                target.u_ref = np.array(self.u_refs[k], dtype=float)
        if self.c is not None:
            if self.preview:
                rc, u = self.c.controller_step_preview(self.cc, x, r)
            else:
                rc, u = self.c.controller_step(self.cc, x, r)
            res2 = getattr(self.cc, "residual", None)
            if rc >= 0 and res2 is not None:
                self.residuals.append(math.sqrt(max(float(res2), 0.0)))
            if rc >= 0 and hasattr(self.cc, "iterations"):  # the status fields of issue 16
                self.iterations.append(int(self.cc.iterations))
                self.line_search.append(int(getattr(self.cc, "line_search_steps", 0)))
            return int(rc), np.asarray(u, dtype=float)
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ConvergenceWarning: the status says it
            try:
                u = self.ctrl.step_preview(x, r) if self.preview else self.ctrl.step(x, r)
            except (ValueError, RuntimeError, ArithmeticError) as e:
                return -1, str(e)
        res2 = getattr(self.ctrl, "residual", None) if self.newton else None
        if res2 is not None:
            self.residuals.append(math.sqrt(max(float(res2), 0.0)))
        return int(getattr(self.ctrl, "status", 0) or 0), np.asarray(u, dtype=float)


def _u_ref_offset(ctx: Context, urefs) -> dict:
    """Algorithm newton keeps its u_ref (cost.u_ref, the spec's) over the run: how far the
    reference's feed-forward is from it (a bias the tracking pays for; the NMPC baseline
    tracks the feed-forward itself)."""
    u_ref = np.asarray(ctx.py.Controller().u_ref, dtype=float).reshape(-1)
    return {"controller_u_ref": u_ref.tolist(),
            "max_feedforward_minus_u_ref": float(np.max(np.abs(np.asarray(urefs) - u_ref), initial=0.0))}


def check_closed_loop(ctx: Context) -> dict:
    """(f) the generated controller on the exact plant, started OFF the reference, next to
    a CasADi tracking NMPC and next to doing nothing, same reference, same Q, R, Q_f.

    Starts: `validation.initial_state` (when given) and `validation.starts` seeded states
    x_ref(0) + s r, r = the validation radius, each |s_i| in [0.5, 1] with a random sign
    (projected onto the sphere for norm-preserving systems). Per start the run passes when

    * every step returns code 0 and a finite input (algorithm newton: a step that did not
      converge, code 1, is a failed step: counted, its input applied, the run goes on; a
      negative code or an exception ends the run) and the state stays finite and within
      DIVERGED times max(start error, radius) of the reference;
    * the error comes down: the RMS of |x - x_ref|_Q = sqrt(e'Qe) over the last TAIL of the
      run is below `closed_loop` (default 1: it must come down at all; 0.5 asks that it
      halves) times its RMS over the first TAIL (equal windows, so an oscillation's phase
      does not decide);
    * it is not worse than doing nothing: its error cost Ts sum e'Qe is below
      `closed_loop_nothing` (default 1) times the better of u = 0 and the feed-forward
      u_ref alone (the error, not the NMPC objective: with the input in the cost, doing
      nothing is cheap whenever R >> Q, and the question is whether the loop helps);
    * when the spec sets `closed_loop_nmpc`, its tracking cost (the NMPC's own objective,
      nmpc.tracking_cost) is at most that many times the NMPC's.

    Ours and the two do-nothing runs of every start come first, within the check's share
    of the budget: a start of ours that does not finish in it, or one that would not fit,
    cuts the check short (budget.cut_short: FAIL, the starts run still reported). The NMPC
    baseline then gets what is left, split over the starts (IPOPT's max_wall_time stops a
    solve there), and a baseline run that does not finish in it is cut short and its
    ratios reported as not measured (None): a comparison, never a verdict on ours, unless
    `closed_loop_nmpc` is set (then it cuts the check short). The figure is the worst
    tail/start error ratio over the starts."""
    Ts = ctx.Ts
    steps = max(1, int(round(float(ctx.model.validation.duration) / Ts)))
    ctx.tick("closed loop, setting up (the reference, the NMPC)")
    mpc = NMPC.for_model(ctx.model, ctx.exact, deadline=ctx.deadline)  # IPOPT gets the time left
    N = mpc.N
    track, ref_kind = ctx.reference()
    refs, urefs = track.sample(Ts * np.arange(steps + 1 + N))
    plant = plant_integrator(ctx.exact, Ts)
    radius = float(np.max(ctx.radius))
    notes: list[str] = []
    m = ctx.exact.m

    if is_newton(ctx.py):
        lam0 = None  # the controller's own cold start (controller_init with NULL), as a user starts it
    else:
        # lam0: Algorithm 1 on the reference, as the paper starts (x0 = x_ref(0)); the plant
        # then starts off the reference, so lam0 is a warm start, not a fit to the start
        lam0, info = ctx.offline_init(refs[0], refs[1])
        if info:
            notes.append(f"lam0: {info}; started from lam = 0")
    ours = _Ours(ctx, lam0, track, Ts)

    def run(policy, x0, label, soft_deadline=None):
        """(xs, us, dts, why, codes): codes = [(k, code)] of the non-zero step codes.
        `soft_deadline` (a perf_counter time, or a function giving it at each step): past it
        the run stops, "budget: cut short at step k"; None: ctx.tick, past ctx.deadline the
        check stops."""
        xs, us, dts, codes = [x0.copy()], [], [], []
        x, why = x0.copy(), ""
        bound = DIVERGED * max(float(np.max(np.abs(x0 - refs[0]))), radius)
        for k in range(steps):
            if soft_deadline is not None:
                ctx.now_doing(f"closed loop, {label}, step {k}/{steps}")
                limit = soft_deadline() if callable(soft_deadline) else soft_deadline
                if limit is not None and time.perf_counter() > limit:
                    why = (f"budget: cut short at step {k}/{steps} (the check's share of validation.budget "
                           "ran out)")
                    break
            else:
                ctx.tick(f"closed loop, {label}, step {k}/{steps}")
            t0 = time.perf_counter()
            try:
                code, u = policy(k, x)
            except CheckTimedOut as e:
                if soft_deadline is None:
                    raise
                why = (f"budget: cut short at step {k}/{steps} ({e}: the check's share of "
                       "validation.budget ran out)")
                break
            except (ValueError, RuntimeError, ArithmeticError) as e:
                code, u = -1, str(e)
            dts.append(time.perf_counter() - t0)
            if code < 0:
                codes.append((k, code))
                why = f"step {k} failed: " + (u if isinstance(u, str) else f"code {code} ({STEP_CODES.get(code, '?')})")
                break
            if code != 0:
                codes.append((k, code))
            u = np.asarray(u, dtype=float).reshape(m)
            if not np.all(np.isfinite(u)):
                why = f"step {k} returned a non-finite input"
                break
            try:
                x = plant(x, u)
            except RuntimeError:  # cvodes gave up: the state ran away within the sample
                why = f"diverged at t = {(k + 1) * Ts:.4g} s (the plant integration failed)"
                break
            us.append(u)
            xs.append(x)
            if not np.all(np.isfinite(x)) or float(np.max(np.abs(x - refs[k + 1]))) > bound:
                why = f"diverged at t = {(k + 1) * Ts:.4g} s (|x - x_ref| > {bound:.3g})"
                break
        return np.array(xs), np.array(us).reshape(len(us), m), np.array(dts), why, codes

    bounds = input_bounds(ctx.model)

    def clip(u):
        return u if bounds is None else np.clip(u, bounds[0], bounds[1])

    grid = None

    def open_loop(us_all, x0, label):
        """run() of a fixed input sequence, in one cvodes call (plant_grid_integrator); the
        divergence test on the result; stepwise where cvodes gives up (to find where)."""
        nonlocal grid
        us_all = np.asarray(us_all, dtype=float).reshape(steps, m)
        try:
            if grid is None:
                grid = plant_grid_integrator(ctx.exact, Ts, steps)
            X = grid(x0, us_all)
        except RuntimeError:
            return run(lambda k, x: (0, us_all[k]), x0, label)
        xs = np.vstack([x0[None, :], X])
        bound = DIVERGED * max(float(np.max(np.abs(x0 - refs[0]))), radius)
        bad = ~np.all(np.isfinite(xs), axis=1) | (np.max(np.abs(xs - refs[:steps + 1]), axis=1) > bound)
        why = ""
        if np.any(bad):
            k = int(np.argmax(bad))
            why = f"diverged at t = {k * Ts:.4g} s (|x - x_ref| > {bound:.3g})"
            xs, us_all = xs[:k + 1], us_all[:k]
        return xs, us_all, np.zeros(0), why, []

    u_ref_figs = bound_figures(urefs[:steps], bounds, Ts, prefix="u_ref_")
    if u_ref_figs.get("u_ref_max_bound_violation", 0.0) > 0.0:
        notes.append("the feed-forward u_ref of the reference leaves the box: the reference cannot be held")
    ours.drive_u_ref(steps, bounds)
    starts = ctx.closed_loop_starts(refs[0])
    tol, tol_nothing, tol_nmpc = ctx.tol("closed_loop"), ctx.tol("closed_loop_nothing"), ctx.tol("closed_loop_nmpc")
    con_tol = ctx.tol("closed_loop_constraints")
    runs = []
    dts_o, dts_n = [], []
    cut_ours = 0
    cut_at = ""  # where the budget cut the check short ("": it did not)
    t_runs = time.perf_counter()
    for si, (label, x0) in enumerate(starts):
        if ctx.late(1.2 * (time.perf_counter() - t_runs) / si if si else 0.0):
            # the budget: another start would not fit (measured on those run): the check is
            # cut short; the starts run are still reported
            cut_at = (f"start {si + 1}/{len(starts)} (it would not fit in what is left: "
                      f"{si} of {len(starts)} starts run)")
            starts = starts[:si]
            break
        ours.start()
        # at the deadline ours is cut short rather than the check timed out: the steps run
        # are reported (their failed steps too), the check is cut short
        o = run(lambda k, x: ours.step(k, x, refs), x0, f"start {si + 1}/{len(starts)} ours ({ours.backend})",
                soft_deadline=lambda: ctx.deadline)
        if o[3].startswith("budget:"):
            cut_ours += 1
            cut_at = f"start {si + 1}/{len(starts)} of ours, step {len(o[1])}/{steps}"
        dts_o.extend(o[2])
        residuals = list(ours.residuals)
        status_fields = ({"iterations_max": max(ours.iterations), "line_search_steps_max": max(ours.line_search),
                          "line_search_steps_total": sum(ours.line_search)} if ours.iterations else {})
        if cut_at:  # ours ran out of the share: no baselines for it, the starts after it not run
            none = (x0[None, :], np.zeros((0, m)), np.zeros(0), "budget: not run", [])
            runs.append((o, none, none, residuals, status_fields))
            starts = starts[:si + 1]
            break
        # doing nothing inside the box: u = 0 and the feed-forward, each clipped to it
        ctx.now_doing(f"closed loop, start {si + 1}/{len(starts)}, u = 0 and the feed-forward")
        z = open_loop(np.tile(clip(np.zeros(m)), (steps, 1)), x0, f"start {si + 1} u = 0")
        f = open_loop(np.array([clip(urefs[k]) for k in range(steps)]), x0, f"start {si + 1} feed-forward")
        runs.append((o, z, f, residuals, status_fields))
    if not runs:
        raise CheckTimedOut(f"closed loop, {cut_at or 'before the first start'}")
    # the NMPC baseline in what is left of the share, split over the starts
    nmpc_runs = []
    for si, (label, x0) in enumerate(starts):
        soft = None
        if ctx.deadline is not None:
            now = time.perf_counter()
            soft = now + max(0.0, 0.97 * (ctx.deadline - now)) / (len(starts) - si)
        mpc._w = mpc._lam_g = None  # every start from a cold NMPC
        mpc.deadline = soft          # and IPOPT itself stops there (max_wall_time)
        n_ = run(lambda k, x: (0, mpc.step(x, refs[k:k + N + 1].T, urefs[k:k + N].T)), x0,
                 f"start {si + 1}/{len(starts)} NMPC", soft_deadline=soft)
        dts_n.extend(n_[2])
        nmpc_runs.append(n_)
    per_start, worst, plot, all_pass = [], 0.0, None, True
    nmpc_cut = 0
    for si, ((label, x0), (o, z, f, residuals, status_fields), n_) in enumerate(zip(starts, runs, nmpc_runs)):
        xs, us, _, why, codes = o
        xs_n, us_n, _, why_n, _ = n_
        xs_z, us_z = z[0], z[1]
        xs_f, us_f = f[0], f[1]
        nmpc_done = not why_n.startswith("budget:")
        nmpc_cut += not nmpc_done
        so, sn = _stats(ctx, mpc.P, xs, us, refs, urefs), _stats(ctx, mpc.P, xs_n, us_n, refs, urefs)
        sz, sf = _stats(ctx, mpc.P, xs_z, us_z, refs, urefs), _stats(ctx, mpc.P, xs_f, us_f, refs, urefs)
        # a do-nothing run cut short by divergence pays for the rest at its last error
        for st, x_ in ((sz, xs_z), (sf, xs_f)):
            if len(x_) < steps + 1:
                st["cost"] = st["error_cost"] = math.inf
        finished = not why and len(us) == steps
        e0 = so["start_error"]
        h = so["head_rms"]
        decay = (so["tail_rms"] / h if h > 0 else (0.0 if so["tail_rms"] == 0 else math.inf)) if finished else math.inf
        nothing = min(sz["error_cost"], sf["error_cost"])
        r_nothing = (so["error_cost"] / nothing if nothing > 0 else
                     (1.0 if so["error_cost"] == 0 else math.inf))
        r_nmpc = so["cost"] / sn["cost"] if sn["cost"] > 0 else (1.0 if so["cost"] == 0 else math.inf)
        if not finished:
            r_nothing = r_nmpc = math.inf
        budget_cut = why.startswith("budget:")
        if budget_cut:  # not measured: the run did not finish in the budget (no verdict, no inf)
            decay = r_nothing = r_nmpc = None
        if not nmpc_done:
            r_nmpc = None  # not measured: the baseline did not finish in the budget
        # input limits: ours must never leave the box (0 exactly); the NMPC has them as bounds
        bf = {**bound_figures(us, bounds, Ts), **bound_figures(us_n, bounds, Ts, at_bound=1e-6, prefix="nmpc_")}
        n_fail = len(codes)
        n_nc = sum(1 for _, c in codes if c == 1)
        fails = []
        if n_fail:
            k1 = codes[0][0]
            fails.append(f"{n_fail} failed step(s) of {len(us) + (1 if why.startswith('step') else 0)} "
                         f"({n_nc} not converged, code 1), the first at t = {k1 * Ts:.4g} s")
        if bf.get("max_bound_violation", 0.0) > 0.0:
            fails.append(f"an input left the box by {bf['max_bound_violation']:.3g}")
        # state constraints (docs/constraints.md): max(0, h) over the run's states, per constraint
        cv, cv_n = con_violations(ctx.model, xs), con_violations(ctx.model, xs_n)
        for lab, v in cv.items():
            if v > con_tol:
                fails.append(f"{lab} violated by {v:.3g} > {con_tol:g}")
        if cv:
            bf = {**bf, "constraint_violation": cv, "nmpc_constraint_violation": cv_n}
        if not finished:
            fails.append(why or "did not finish")
        if not budget_cut and not decay < tol:
            fails.append(f"error did not come down: RMS last/first {TAIL:.0%} = {decay:.3g} > {tol:g}")
        if not budget_cut and not r_nothing < tol_nothing:
            fails.append(f"worse than doing nothing: J/J_nothing = {r_nothing:.3g}")
        if math.isfinite(tol_nmpc) and not budget_cut:
            if r_nmpc is None:
                fails.append(f"J/J_NMPC not measured: the NMPC baseline {why_n}")
                # closed_loop_nmpc is set: the baseline is part of the verdict
                cut_at = cut_at or f"the NMPC baseline of start {si + 1}/{len(starts)}, step {len(us_n)}/{steps}"
            elif not r_nmpc <= tol_nmpc:
                fails.append(f"J/J_NMPC = {r_nmpc:.3g} > {tol_nmpc:g}")
        ok = not fails
        all_pass &= ok
        worst = worst if decay is None else max(worst, decay)
        per_start.append({
            "start": label, "x0": x0.tolist(), "passed": ok, "why": "; ".join(fails),
            "steps_run": len(us), "failed_steps": n_fail, "not_converged_steps": n_nc,
            "failed_step_times_s": [k * Ts for k, _ in codes[:20]],
            "residual_median": float(np.median(residuals)) if residuals else None,
            "residual_max": float(np.max(residuals)) if residuals else None, **status_fields,
            "start_error": e0, "tail_error": so["tail_error"], "peak_error": so["peak_error"],
            "tail_over_head_rms": decay, "head_rms": so["head_rms"], "tail_rms": so["tail_rms"],
            "tail_error_nmpc": sn["tail_error"] if nmpc_done else None,
            "tail_error_zero_input": None if budget_cut else sz["tail_error"],  # not run when cut
            "tail_error_feedforward": None if budget_cut else sf["tail_error"],
            "cost": so["cost"], "cost_nmpc": sn["cost"] if nmpc_done else None,
            "error_cost": so["error_cost"], "error_cost_nmpc": sn["error_cost"] if nmpc_done else None,
            "error_cost_zero_input": None if budget_cut else sz["error_cost"],
            "error_cost_feedforward": None if budget_cut else sf["error_cost"],
            "cost_ratio_nmpc": r_nmpc, "cost_ratio_nothing": r_nothing,
            "nmpc_failed": why_n, "nmpc_steps_run": len(us_n), **bf,
            "mae": None if so["mae"] is None else dict(zip(ctx.model.states, so["mae"].tolist())),
            "mae_nmpc": None if sn["mae"] is None else dict(zip(ctx.model.states, sn["mae"].tolist()))})
        if not ok:
            notes.append(f"{label}: " + "; ".join(fails))
        if plot is None or (not ok and plot.get("passed", True)):
            plot = {"t": (Ts * np.arange(len(xs))).tolist(), "x": xs.tolist(),
                    "t_nmpc": (Ts * np.arange(len(xs_n))).tolist(), "x_nmpc": xs_n.tolist(),
                    "t_zero": (Ts * np.arange(len(xs_z))).tolist(), "x_zero": xs_z.tolist(),
                    "ref": refs[:steps + 1].tolist(), "states": list(ctx.model.states),
                    "start": label, "passed": ok}
    if mpc.stats.failures:
        notes.append(f"IPOPT reported {mpc.stats.failures} unsuccessful solves")
    if nmpc_cut:
        notes.append(f"the NMPC baseline did not finish {nmpc_cut} of {len(starts)} start(s) in the budget "
                     "(J/J_NMPC not measured there)")
    first = per_start[0]
    con = {}
    if "constraint_violation" in first:
        con = {"constraint_violation": {lab: max(s["constraint_violation"][lab] for s in per_start)
                                        for lab in first["constraint_violation"]},
               "nmpc_constraint_violation": {lab: max(s["nmpc_constraint_violation"][lab] for s in per_start)
                                             for lab in first["nmpc_constraint_violation"]},
               "constraint_tolerance": con_tol}

    def worst_of(key):
        v = [s[key] for s in per_start if s[key] is not None]
        return max(v) if v else None
    n_failed = sum(s["failed_steps"] for s in per_start)
    res_all = [s["residual_max"] for s in per_start if s["residual_max"] is not None]
    row = result(
        "closed_loop", worst, tol, all_pass,
        figures={"criterion": (f"per start: no failed step (a non-zero step code, not converged included) "
                               f"and no divergence; "
                               f"RMS |e|_Q over the last {TAIL:.0%} < {tol:g} x over the first {TAIL:.0%}; error cost Ts sum e'Qe < {tol_nothing:g} x "
                               f"min(u = 0, feed-forward alone)"
                               + (f"; cost <= {tol_nmpc:g} x NMPC" if math.isfinite(tol_nmpc) else "")),
                 "reference": ref_kind, "controller": ours.backend, "controller_form": ours.form(),
                 **(_u_ref_offset(ctx, urefs[:steps]) if ours.newton else {}),
                 "starts": per_start,
                 "failed_steps": n_failed,
                 "not_converged_steps": sum(s["not_converged_steps"] for s in per_start),
                 "residual_max": max(res_all) if res_all else None,
                 "max_abs_error": max(s["peak_error"] for s in per_start),
                 "max_abs_error_nmpc": worst_of("tail_error_nmpc"),
                 "cost_ratio": worst_of("cost_ratio_nmpc"),
                 "cost_ratio_nothing": worst_of("cost_ratio_nothing"),
                 "mae": first["mae"], "mae_nmpc": first["mae_nmpc"],
                 "time_per_step_s": float(np.mean(dts_o)) if len(dts_o) else math.nan,
                 "time_per_step_nmpc_s": float(np.mean(dts_n)) if len(dts_n) else math.nan,
                 "steps": steps, "nmpc_horizon": N, "nmpc_horizon_s": N * Ts,
                 "nmpc_terminal_weight": "N Ts Q_f", "nmpc_cut_short": nmpc_cut,
                 "cut_short_by_budget": cut_ours, "starts_run": len(per_start),
                 "max_abs_u_ref": float(np.max(np.abs(urefs[:steps]), initial=0.0)),
                 **u_ref_figs,
                 **({"max_bound_violation": max(s["max_bound_violation"] for s in per_start),
                     "saturation_time_s": max(s["saturation_time_s"] for s in per_start),
                     "nmpc_max_bound_violation": max(s["nmpc_max_bound_violation"] for s in per_start),
                     "nmpc_saturation_time_s": max(s["nmpc_saturation_time_s"] for s in per_start)}
                    if bounds is not None else {}), **con},
        note="; ".join(notes), plot=plot)
    return cut_short(row, f"closed loop, {cut_at}") if cut_at else row
