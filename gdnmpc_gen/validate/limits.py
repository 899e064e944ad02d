"""Input limits in `validate`: the box of the spec's `constraints` section, and the
figures every closed-loop run reports with it (the largest bound violation, which must be
0 exactly, and the time spent with an input at a bound)."""

from __future__ import annotations

import numpy as np


def input_bounds(model):
    """(u_min, u_max) as arrays (+-inf where unbounded), or None without constraints."""
    limits = getattr(model, "limits", None)
    if limits is None:
        return None
    return np.asarray(limits.u_min, float), np.asarray(limits.u_max, float)


def bound_figures(us, bounds, Ts: float, *, at_bound: float = 0.0, prefix: str = "") -> dict:
    """{max_bound_violation, saturation_time_s} of the inputs `us` (steps, m): the largest
    amount by which an input left the box, and Ts times the samples with some input within
    `at_bound` of a bound (0: exactly at it, as the generated controller's clamp puts it;
    an interior-point NMPC only comes within its tolerance). {} without bounds."""
    if bounds is None:
        return {}
    lo, hi = bounds
    us = np.asarray(us, float).reshape(-1, lo.size)
    if not len(us):
        return {prefix + "max_bound_violation": 0.0, prefix + "saturation_time_s": 0.0}
    viol = float(np.max(np.maximum(np.maximum(lo - us, us - hi), 0.0)))
    span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    sat = np.any((us <= lo + at_bound * span) | (us >= hi - at_bound * span), axis=1)
    return {prefix + "max_bound_violation": viol, prefix + "saturation_time_s": float(Ts * np.sum(sat))}
