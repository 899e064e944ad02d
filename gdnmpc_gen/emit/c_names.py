"""Short names in the body of the generated .c file, as CasADi's code generator writes them
(`#define casadi_f0 CASADI_PREFIX(f0)`): every `<name>_` / `<NAME>_` identifier of the
file that is file-local (a static function or table) or a type or macro of the header is
written `gd_<rest>` / `GD_<rest>` once a `#define` maps it, where that saves bytes. The
block of defines follows the header's #include and is #undef'd at the end of the file, so
a unity build of two controllers still compiles; what the compiler and linker see (the
symbols, the header) keeps the full prefix. Strings and comments are left as written."""

from __future__ import annotations

import re

from ..errors import EmitError

SHORT, SHORT_MACRO = "gd_", "GD_"

_TOKENS = re.compile(r'"(?:\\.|[^"\\\n])*"|\'(?:\\.|[^\'\\\n])*\'|/\*.*?\*/|//[^\n]*|[A-Za-z_]\w*', re.S)


def _identifiers(text: str):
    """(start, end, identifier) of every identifier outside strings and comments."""
    for m in _TOKENS.finditer(text):
        tok = m.group(0)
        if tok[0].isalpha() or tok[0] == "_":
            yield m.start(), m.end(), tok


def _static_names(text: str, p: str) -> set[str]:
    """The `<p>_` names a file-scope `static` declaration declares (a function, a table):
    the last prefixed identifier before its '(', '[' or '='."""
    out = set()
    for line in text.splitlines():
        if not line.startswith("static "):
            continue
        head = re.split(r"[(\[=]", line, maxsplit=1)[0]
        names = re.findall(rf"\b{re.escape(p)}_\w+", head)
        if names:
            out.add(names[-1])
    return out


def aliases(text: str, p: str, P: str) -> dict[str, str]:
    """full name -> short name for the file-local functions and tables, the header's types
    (`<p>_real_t`, `<p>_controller_t`) and macros (`<P>_*`) the .c uses, each only where
    its uses save more than its #define and #undef lines cost. Public functions keep
    their names (a reader greps the .c for them)."""
    counts: dict[str, int] = {}
    for _, _, tok in _identifiers(text):
        counts[tok] = counts.get(tok, 0) + 1
    wanted = _static_names(text, p) | {f"{p}_real_t", f"{p}_controller_t"}
    out: dict[str, str] = {}
    for name, n in sorted(counts.items()):
        if name in wanted:
            short = SHORT + name[len(p) + 1:]
        elif name.startswith(P + "_") and name != P + "_H":
            short = SHORT_MACRO + name[len(P) + 1:]
        else:
            continue
        cost = len(f"#define {short} {name}\n#undef {short}\n")
        if n * (len(name) - len(short)) > cost:
            out[name] = short
    used = set(counts)
    clash = sorted(s for s in out.values() if s in used)
    if clash:
        raise EmitError(f"{p}.c: short names {clash} are already identifiers of the file")
    return out


def shorten(text: str, p: str, P: str) -> str:
    """The .c text with its aliases (`aliases`) written short, mapped after the header's
    #include and #undef'd at the end; the text as it was if that is not shorter."""
    table = aliases(text, p, P)
    if not table:
        return text
    include = f'#include "{p}.h"\n'
    at = text.find(include)
    if at < 0:
        raise EmitError(f"{p}.c: no {include.strip()} line to put the short names after")
    at += len(include)
    parts, last = [], 0
    for start, end, tok in _identifiers(text):
        if tok in table and start >= at:
            parts += [text[last:start], table[tok]]
            last = end
    body = "".join(parts) + text[last:]
    defines = "".join(f"#define {short} {name}\n" for name, short in table.items())
    undefs = "".join(f"#undef {short}\n" for short in table.values())
    head = "\n/* short names of this file (#undef'd at its end): gd_x is <name>_x, GD_X is <NAME>_X */\n"
    body = body[:at] + head + defines + body[at:]
    out = body.rstrip("\n") + "\n\n" + undefs
    return out if len(out) < len(text) else text   # (a short prefix: nothing to gain)


def expand(text: str) -> str:
    """The .c text with its short names written in full again and their #define and #undef
    lines dropped (what a reader or a test greps for: `<name>_solve(`)."""
    table = dict(re.findall(rf"^#define ((?:{SHORT}|{SHORT_MACRO})\w+) (\w+)$", text, re.M))
    kept = [line for line in text.splitlines(keepends=True)
            if not re.match(rf"#(?:define|undef) (?:{SHORT}|{SHORT_MACRO})\w+\b", line)]
    text = "".join(kept)
    parts, last = [], 0
    for start, end, tok in _identifiers(text):
        if tok in table:
            parts += [text[last:start], table[tok]]
            last = end
    return "".join(parts) + text[last:]
