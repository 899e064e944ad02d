"""Output of `validate`: a terminal table, machine-readable JSON, PNG plots."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def _clean(v: Any) -> Any:
    """JSON-safe: numpy to Python, non-finite floats to strings ("inf", "nan")."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else str(f)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return v


def summary(model, results: list[dict], *, seconds: float, generated_dir: str | None = None) -> dict:
    return _clean({
        "spec": model.source, "name": model.name,
        "passed": all(r["passed"] for r in results),
        "seconds": round(seconds, 3),
        "generated_dir": generated_dir,
        "checks": [{k: v for k, v in r.items() if k != "plot"} for r in results],
    })


def to_json(doc: dict) -> str:
    return json.dumps(doc, indent=2, sort_keys=False)


def _fmt(x: float) -> str:
    if x is None:
        return "n/a"
    if not isinstance(x, (int, float)) or not math.isfinite(x):
        return str(x)
    return f"{x:.3e}"


#: the result column of the table per check status (checks.PASS, FAIL, NOT_APPLICABLE, NO_REFERENCE)
VERDICT = {"pass": "PASS", "fail": "FAIL", "n/a": "N/A", "reference did not converge": "NO REFERENCE"}


def _verdict(r: dict) -> str:
    return VERDICT.get(r.get("status"), "PASS" if r["passed"] else "FAIL")


def _fig(r: dict) -> str:
    if (r.get("figures") or {}).get("timed_out"):
        return "cut short"  # by the budget: no figure (budget.cut_short)
    return "n/a" if r.get("status") == "n/a" else _fmt(r["figure"])


def table(doc: dict) -> str:
    """The terminal view: one row per check and a verdict line."""
    rows = [("check", "figure", "tolerance", "result")]
    for r in doc["checks"]:
        rows.append((r["name"], _fig(r), _fmt(r["tolerance"]), _verdict(r)))
    w = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(row)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    shown: dict[str, list[str]] = {}  # one line per note: the four Algorithm-1 rows share theirs
    for r in doc["checks"]:
        if (not r["passed"] or r.get("status") not in (None, "pass")) and r.get("note"):
            shown.setdefault(r["note"], []).append(r["name"])
    lines.extend(f"  {', '.join(names)}: {note}" for note, names in shown.items())
    cl = next((r for r in doc["checks"] if r["name"] == "closed_loop"), None)
    if cl and cl.get("figures", {}).get("starts"):
        f = cl["figures"]
        lines.append(f"closed loop: reference {f['reference']}")
        if f.get("controller"):
            lines.append(f"  controller: {f['controller']}, {f.get('controller_form', '')}; "
                         f"failed steps {f.get('failed_steps', 0)} (not converged {f.get('not_converged_steps', 0)})")
        lines.append(f"  pass per start: {f['criterion']}")
        head = ("start", "|e0|_Q", "last/first", "tail ours", "tail NMPC", "tail u=0",
                "tail ff", "E/E_nothing", "J/J_NMPC", "result")
        rows = [head] + [(s["start"], _fmt(s["start_error"]), _fmt(s["tail_over_head_rms"]),
                          _fmt(s["tail_error"]), _fmt(s["tail_error_nmpc"]),
                          _fmt(s["tail_error_zero_input"]), _fmt(s["tail_error_feedforward"]),
                          _fmt(s["cost_ratio_nothing"]), _fmt(s["cost_ratio_nmpc"]),
                          "PASS" if s["passed"] else "FAIL") for s in f["starts"]]
        w = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines.extend("  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows)
        lines.append("  (|e|_Q = sqrt(e'Qe); tail = max over the last 20 %; E = Ts sum e'Qe; "
                     "J = the NMPC's objective)")
        lines.append(f"  time/step ours {_fmt(f['time_per_step_s'])} s, NMPC {_fmt(f['time_per_step_nmpc_s'])} s "
                     f"({f.get('nmpc_horizon', '?')}-step horizon)")
    g = doc.get("step_size")
    if g and g.get("note"):
        lines.append(f"step size: {g['note']}")
    elif g:
        lines.append(f"step size: mu = {_fmt(g['step_size'])}, largest safe 1/(Ts lambda_max(M Q_f M)) "
                     f"over the region = {_fmt(g['safe_step_size'])}")
        if g.get("warning"):
            lines.append(f"warning: {g['warning']}")
    nfail = sum(not r["passed"] for r in doc["checks"])
    other = [r for r in doc["checks"] if r["passed"] and r.get("status") not in (None, "pass")]
    tail = (f" ({len(other)} not judged: " + ", ".join(f"{r['name']} {_verdict(r)}" for r in other) + ")"
            if other else "")
    ncut = sum(bool((r.get("figures") or {}).get("timed_out")) for r in doc["checks"])
    cut = f", {ncut} of them cut short by validation.budget" if ncut else ""
    lines.append(f"{doc['name']}: " + ("all checks passed" if nfail == 0 else
                                      f"{nfail} check(s) FAILED{cut}") + tail + f" in {doc['seconds']:.1f} s")
    return "\n".join(lines)


def write_report(report_dir, doc: dict, results: list[dict]) -> list[Path]:
    """summary.json plus PNG plots (series error vs t and M, closed loop, TPBVP)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "summary.json"]
    written[0].write_text(to_json(doc) + "\n")
    by = {r["name"]: r for r in results}

    def floor(v):
        return np.maximum(np.asarray(v, dtype=float), 1e-17)

    s = by.get("series", {}).get("plot")
    if s:
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        ax[0].semilogy(s["t"], floor(s["err_t"]), "o-")
        ax[0].set_xlabel("t [s]")
        ax[0].set_ylabel("relative error vs truncated PMP")
        ax[0].set_title("series error against t (sample 0)")
        ax[1].semilogy(s["orders"], floor(s["err_m"]), "o-")
        ax[1].set_xlabel("series terms kept (order)")
        ax[1].set_title("series error at Ts against M")
        for a in ax:
            a.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        written.append(out / "series_error.png")
        fig.savefig(written[-1], dpi=100)
        plt.close(fig)
    c = by.get("closed_loop", {}).get("plot")
    if c:
        n = len(c["states"])
        fig, ax = plt.subplots(n, 1, figsize=(9, 2.2 * n), sharex=True, squeeze=False)
        x, xn, ref = np.array(c["x"]), np.array(c["x_nmpc"]), np.array(c["ref"])
        k = min(len(ref), len(c["t"]))
        for i in range(n):
            a = ax[i, 0]
            a.plot(c["t"][:k], ref[:k, i], "k:", label="reference")
            a.plot(c["t"], x[:, i], label="gdnmpc (ours)")
            a.plot(c["t_nmpc"], xn[:, i], "--", label="CasADi NMPC")
            if c.get("x_zero"):
                a.plot(c["t_zero"], np.array(c["x_zero"])[:, i], ":", color="grey", label="u = 0")
            a.set_ylabel(c["states"][i])
            a.grid(True, alpha=0.3)
        ax[0, 0].legend(loc="best", fontsize=8)
        ax[0, 0].set_title(f"closed loop from {c.get('start', 'the start')}")
        ax[-1, 0].set_xlabel("t [s]")
        fig.tight_layout()
        written.append(out / "closed_loop.png")
        fig.savefig(written[-1], dpi=100)
        plt.close(fig)
    p = by.get("tpbvp", {}).get("plot")
    if p:
        fig, ax = plt.subplots(figsize=(7, 4))
        if p["residuals"]:
            ax.semilogy(range(len(p["residuals"])), floor(p["residuals"]), "o", label="|phi(lam*) - x_f| (CasADi)")
        if p["differences"]:
            ax.semilogy(range(len(p["differences"])), floor(p["differences"]), "s",
                        label="lam offline_init vs CasADi, truncated model (range M)")
        if p.get("differences_exact"):
            ax.semilogy(range(len(p["differences_exact"])), floor(p["differences_exact"]), "d",
                        label="lam offline_init vs CasADi, exact model (range M)")
        if p["hits"]:
            ax.semilogy(range(len(p["hits"])), floor(p["hits"]), "^", label="miss of offline lam on exact phi")
        ax.set_xlabel("sample")
        ax.set_title("TPBVP at T = Ts")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(out / "tpbvp.png")
        fig.savefig(written[-1], dpi=100)
        plt.close(fig)
    return written


# --- JUnit XML ----------------------------------------------------------------------

def _junit_num(x: Any) -> str:
    """A figure or tolerance for a JUnit message: %.3e, or the text of inf/nan."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return str(x)
    return _fmt(float(x))


def junit(doc: dict) -> str:
    """The summary document (see `summary`) as JUnit XML.

    One <testsuite> named after the spec, one <testcase> per check (classname
    `gdnmpc_validate.<name>`), the figure and tolerance in the <system-out> of every case
    and in the `message` of a <failure> element for each failed check, so GitLab, Jenkins
    and GitHub test reporters show what was measured against what bound."""
    import xml.etree.ElementTree as ET

    checks = doc["checks"]
    nfail = sum(not c["passed"] for c in checks)
    nskip = sum(c["passed"] and c.get("status") not in (None, "pass") for c in checks)
    seconds = f"{float(doc.get('seconds', 0.0)):.3f}"
    root = ET.Element("testsuites", {"name": "gdnmpc-gen validate", "tests": str(len(checks)),
                                     "failures": str(nfail), "errors": "0", "time": seconds})
    suite = ET.SubElement(root, "testsuite", {
        "name": str(doc["name"]), "tests": str(len(checks)), "failures": str(nfail),
        "errors": "0", "skipped": str(nskip), "time": seconds})
    props = ET.SubElement(suite, "properties")
    for k in ("spec", "name", "generated_dir"):
        if doc.get(k) is not None:
            ET.SubElement(props, "property", {"name": k, "value": str(doc[k])})
    for c in checks:
        case = ET.SubElement(suite, "testcase", {"classname": f"gdnmpc_validate.{doc['name']}",
                                                 "name": str(c["name"])})
        fig, tol = _junit_num(c["figure"]), _junit_num(c["tolerance"])
        verdict = _verdict(c)
        text = f"{c['name']}: figure {fig}, tolerance {tol}: {verdict}"
        if c.get("note"):
            text += f"; {c['note']}"
        figures = c.get("figures") or {}
        details = "\n".join(f"{k} = {v}" for k, v in figures.items()
                            if not isinstance(v, (list, dict)))
        if not c["passed"]:
            fail = ET.SubElement(case, "failure", {
                "message": f"check {c['name']} failed: figure {fig}, tolerance {tol}"
                           + (f"; {c['note']}" if c.get("note") else ""),
                "type": "ValidationCheckFailed"})
            fail.text = text + ("\n" + details if details else "")
        elif c.get("status") not in (None, "pass"):  # N/A, reference did not converge: not judged
            ET.SubElement(case, "skipped", {"message": f"{c['name']}: {verdict}"
                                            + (f"; {c['note']}" if c.get("note") else "")})
        out = ET.SubElement(case, "system-out")
        out.text = text + ("\n" + details if details else "")
    ET.indent(root)
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            + ET.tostring(root, encoding="unicode") + "\n")


def write_junit(path, doc: dict) -> Path:
    """Write `junit(doc)` to `path` (parent directories are created)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(junit(doc), encoding="utf-8")
    return p
