"""The input box (spec section ``constraints``, docs/limits.md): every input a step or
`input_at` returns is the minimiser of the Hamiltonian over the box (`project`): the clamp
of the unconstrained u* for a diagonal R, the exact R-metric projection (`ir.ProjectBox`)
for a full one. Anti-windup is conditional integration (`anti_windup_descent`). Newton's
shooting splits a sub-interval at the switching times (`box_segment`)."""

from __future__ import annotations

from .. import ir
from ..ir import (Assign, Axpy, Break, Call, Clamp, Const, Copy, Dot, Fill, Flag, Freeze, Horner, If, Less, Loop,
                   Not, ProjectBox, Return, Setting, Var)
from .common import (NU, _by_name, _has, call, limited)

def limit_locals(program: ir.Program) -> tuple[Var, ...]:
    """The locals `project` and `anti_windup_descent` use (u_lo, u_hi, and R for a full R)."""
    if not limited(program):
        return ()
    out = (Var("u_lo", NU), Var("u_hi", NU))
    return out + ((Var("r", ("NU", "NU")),) if _has(program, "input_weight") else ())


def load_limits(program: ir.Program) -> tuple:
    """u_lo, u_hi (and r) from the program's constants; once per procedure, first."""
    if not limited(program):
        return ()
    ops = (call(program, "limits", "u_lo", "u_hi"),)
    return ops + ((call(program, "input_weight", "r"),) if _has(program, "input_weight") else ())


def project(program: ir.Program, dst: str, src: str) -> tuple:
    """dst = the minimiser of H over the box given src, the unconstrained u* (dst may be
    src for a diagonal R). H(u) = H(u*) + 1/2 (u - u*)^T R (u - u*), so this is the
    R-metric projection of u* on the box: the clamp when R is diagonal, `ProjectBox`
    otherwise. Needs `load_limits` before it. Newton's shooting map can call this per
    sub-interval the same way."""
    if not limited(program):
        return () if dst == src else (Copy(dst, src),)
    if _has(program, "input_weight"):
        if dst == src:
            raise ValueError("project: a full R needs dst != src")
        return (ProjectBox(dst, src, "r", "u_lo", "u_hi"),)
    return ((Copy(dst, src),) if dst != src else ()) + (Clamp(dst, "u_lo", "u_hi"),)


def anti_windup_descent(program: ir.Program, x_o: str, x_meas: str, x_ref: str, d: str) -> tuple:
    """d = the descent step with conditional integration. In input coordinates the step is
    z = R^-1 G~^T(x_o) Q_f (x_meas - x_ref) (d = G~(x_o) z); lam += mu d moves the
    unconstrained input v = -R^-1 G~^T(x) lam by mu dv, dv = -R^-1 G~^T(x) d. Entries of z
    whose input is at or beyond a bound (v at x_meas from the current lam) with dv
    pushing it further out are zeroed (`Freeze`) and d rebuilt from the rest; lam then
    integrates nothing along the saturated directions (docs/limits.md has the linearised
    argument). Locals: z, v, dv (NU)."""
    return (call(program, "input_descent", x_o, x_meas, x_ref, "z"),
            call(program, "lift", x_o, "z", d),
            call(program, "control", x_meas, "c.lam", "v"),
            call(program, "control", x_meas, d, "dv"),
            Freeze("z", "v", "dv", "u_lo", "u_hi"),
            call(program, "lift", x_o, "z", d))


def newton_box_start(program: ir.Program) -> tuple:
    """Once per procedure, before any shooting: the box and the +-1 vectors `_side` uses
    (passed to every box_segment, not reloaded per sub-interval)."""
    if not limited(program):
        return ()
    # the kernel called without theta: bind_theta passes c.theta or newton_solve_theta's theta
    return (Call("limits", ("u_lo", "u_hi")), Fill("pone", 1.0), Fill("mone", -1.0))


def _side(v: str, ih: str, il: str) -> tuple:
    """Where v lies against the box, as two indicators: ih = 1 where v < hi, il = 1 where
    v > lo (`Freeze` of a vector of ones: it zeroes where v is at or beyond hi and the
    change is +1, or at or below lo and the change is -1). The pair changes exactly when
    an input enters or leaves its bound."""
    return (Fill(ih, 1.0), Freeze(ih, v, "pone", "u_lo", "u_hi"),
            Fill(il, 1.0), Freeze(il, v, "mone", "u_lo", "u_hi"))


def _active_set(v: str) -> tuple:
    """The active set where the unconstrained minimiser is v: ih0, il0 (`_side`), free = 1
    inside the box (ih0 and il0), ubnd = the clamp of v (a saturated input's bound, exact)."""
    return _side(v, "ih0", "il0")[2:] + _free_and_bound(v)


def _free_and_bound(v: str) -> tuple:
    """free, ubnd of `_active_set` (ih0 with them; il0 is only the switch search's)."""
    return _side(v, "ih0", "il0")[:2] + (Copy("free", "ih0"), Freeze("free", v, "mone", "u_lo", "u_hi"),
                                          Copy("ubnd", v), Clamp("ubnd", "u_lo", "u_hi"))


def _changed(t) -> tuple:
    """chg > 0 iff the active set of v(t) (the unconstrained series vs at t) differs from
    the piece's (ih0, il0)."""
    return (Horner("vt", "vs", t), *_side("vt", "ih", "il"),
            Axpy("dih", "ih", Const(-1.0), "ih0"), Dot("chg", "dih", "dih"),
            Axpy("dih", "il", Const(-1.0), "il0"), Dot("chg2", "dih", "dih"),
            Assign("chg", "chg", None, "chg2"))


def box_segment(program: ir.Program, tangent: bool, low: bool = False) -> tuple:
    """One sub-interval with input limits (docs/limits.md, newton), from (xs, ls) (and the
    tangent block sx, sl) over `length`: the series is only piecewise analytic, so it is
    split at the switching times. The active set is decided at the start (the clamp of the
    unconstrained v = u_ref - R^-1 G~^T lam: an input beyond its bound is saturated there,
    a constant, the rest free), the series runs with it (kernel inputs free, ubnd), and
    its unconstrained input series vs is sampled at switch_samples points for the first
    change of the active set, located by switch_bisections halvings; the series restarts
    there (from the Horner values, with the active set of v at that point), at most
    `switches` times per segment, then the last active set holds to the end. u*(t) is
    continuous across a switch, so the chained tangent block needs no jump term; a
    saturated input's tangent is 0. Without the tangent, usum accumulates the integral of
    u over the segment (the held input of newton_step). `low` (jacobian_order below
    series.order, an inexact Jacobian): the full-order series is a call of its own (its v
    finds the switches, its a, b carry the state) and the tangent kernel's own primal rows
    (ja, jb, jc, jv) are its lower-order copy, as newton's `segment`."""
    names = {"x0": "xs", "lam0": "ls", "r": "r", "uref": "uref", "free": "free", "ubnd": "ubnd",
             "dx0": "sx", "dlam0": "sl", "a": "a", "b": "b", "c": "cs", "v": "vs",
             "da": "da", "db": "db", "dc": "dcs", "dv": "dvs", "mb": "ms"}
    if tangent and low:
        piece = [_by_name(program, "newton_series", names),
                 _by_name(program, "newton_tangent", dict(names, a="ja", b="jb", c="jc", v="jv"))]
    else:
        piece = [_by_name(program, "newton_tangent" if tangent else "newton_series", names)]
    piece += [
        Assign("tp", "rem"),
        Assign("sw", Const(0.0)),
        # tb before the branch: read after it only when sw is set, but gcc -O2 cannot always
        # see that (-Werror=maybe-uninitialized, depending on what it inlines)
        Assign("tb", Const(0.0)),
        If(Less("pc", Setting("switches")), (
            # first sample at which the active set differs, then bisection on [ta, tb]
            Assign("dt", "rem", Const(1.0 / program.setting("switch_samples"))),
            Loop("sq", Setting("switch_samples"), (
                Assign("ta", "tb"),
                Assign("tb", "dt", None, "tb"),
                *_changed("tb"),
                If(Less(Const(0.0), "chg"), (Assign("sw", Const(1.0)), Break())),
            )),
            If(Flag("sw"), (
                Loop("bi", Setting("switch_bisections"), (
                    Assign("tm", "ta", Const(0.5)),
                    Assign("tm", "tb", Const(0.5), "tm"),
                    *_changed("tm"),
                    If(Less(Const(0.0), "chg"), (Assign("tb", "tm"),), (Assign("ta", "tm"),)),
                )),
                Assign("tp", "tb"),
            )),
        )),
        Horner("xs", "a", "tp"), Horner("ls", "b", "tp"),
    ]
    if tangent:
        piece += [Horner("sx", "da", "tp"), Horner("sl", "db", "tp")]
    else:
        piece += [Horner("um", "cs", "tp", mean=True), Axpy("usum", "usum", "tp", "um")]
    piece += [
        If(Not(Flag("sw")), (Break(),)),
        # restart at tb with the active set of v there (on the far side of the switch)
        Horner("vt", "vs", "tb"), *_active_set("vt"),
        Assign("rem", "tb", Const(-1.0), "rem"),
    ]
    return (Assign("rem", "length"),
            Call("newton_control", ("xs", "ls", "uref", "vt")), *_active_set("vt"),
            Loop("pc", Setting("pieces"), tuple(piece)), Return(0))
