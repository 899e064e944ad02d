"""The generated C under AddressSanitizer, UBSan and valgrind, and its "no allocation, no
global mutable state" promise (docs/api.md section 4) checked on the source and on the
object file.

Each checker is first shown to fire on a small hand-written C file with the defect, so a
pass on the generated code means something.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import buildcache

REPO = Path(__file__).resolve().parents[1]
SPEC_FILES = sorted((REPO / "specs").glob("*.yaml"))
IDS = [p.stem for p in SPEC_FILES]

GCC = shutil.which("gcc")
VALGRIND = shutil.which("valgrind")
NM = shutil.which("nm")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not installed")
needs_valgrind = pytest.mark.skipif(VALGRIND is None or GCC is None, reason="valgrind (or gcc) not installed")
needs_nm = pytest.mark.skipif(NM is None or GCC is None, reason="nm (binutils) or gcc not installed")

STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
SAN_FLAGS = STRICT + ["-O1", "-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer"]
SAN_ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1",
           "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
# Anything a sanitizer prints when it finds something.
SAN_REPORT = re.compile(r"AddressSanitizer|LeakSanitizer|UndefinedBehaviorSanitizer|runtime error:")
SELFTEST_OK = re.compile(r"^(\d+) passed, 0 failed$", re.M)
WRITABLE_NM_TYPES = set("DdBbGgSs")   # initialised / zero-initialised (small) data


@pytest.fixture(scope="module")
def generated():
    """name -> absolute DIR/c of each spec in specs/, compiled once per run (read only)."""
    return {spec.stem: buildcache.compiled(spec).resolve() / "c" for spec in SPEC_FILES}


def _c_dir(generated, spec_stem: str) -> tuple[Path, str]:
    c_dir = generated[spec_stem]
    (header,) = [p for p in c_dir.glob("*.h")]
    return c_dir, header.stem


def _gcc(args: list[str], cwd: Path) -> None:
    proc = subprocess.run([GCC, *args], cwd=cwd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0 and not proc.stderr.strip(), f"gcc {' '.join(args)}:\n{proc.stderr}"


def _run(exe: Path, env: dict | None = None, prefix: list[str] = (),
         args: list[str] = ()) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([*prefix, str(exe), *args], cwd=exe.parent, capture_output=True, text=True,
                          timeout=900, env=full_env)


# ---------------------------------------------------------------------------------------
# Source and object checks (pure functions, tested on hand-written C first)

def _strip_c(text: str) -> str:
    """Source without comments, string/char literals and preprocessor lines, so only
    declarations and code remain."""
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    text = re.sub(r"//[^\n]*", " ", text)
    text = re.sub(r'"(?:\\.|[^"\\\n])*"', '""', text)
    text = re.sub(r"'(?:\\.|[^'\\\n])*'", "''", text)
    text = re.sub(r"^[ \t]*#(?:[^\n]*\\\n)*[^\n]*", " ", text, flags=re.M)
    return text


def _match_brace(s: str, i: int) -> int:
    depth = 0
    for j in range(i, len(s)):
        if s[j] == "{":
            depth += 1
        elif s[j] == "}":
            depth -= 1
            if depth == 0:
                return j
    raise AssertionError("unbalanced braces in C source")


def file_scope_declarations(text: str) -> list[tuple[str, str]]:
    """(kind, text) of every file-scope item: 'function' (a definition), 'prototype',
    'type' (typedef or tag declaration) or 'object' (a variable)."""
    s = _strip_c(text)
    items, buf, i = [], "", 0
    while i < len(s):
        ch = s[i]
        if ch == "{":
            j = _match_brace(s, i)
            head = " ".join(buf.split())
            if head.endswith(")") and "=" not in head and not head.startswith("typedef"):
                items.append(("function", head))
                buf = ""
            else:                                  # an initializer or a struct body
                buf += "{}"
            i = j + 1
            continue
        if ch == ";":
            d = " ".join(buf.split())
            buf = ""
            if d:
                items.append((_classify(d), d))
        else:
            buf += ch
        i += 1
    return items


def _classify(d: str) -> str:
    if d.startswith("typedef ") or re.fullmatch(r"(struct|union|enum)\s+\w+\s*(\{\})?", d):
        return "type"
    first_paren = d.find("(")
    if (first_paren > 0 and "=" not in d and d.endswith(")")
            and not re.match(r"\(\s*\*", d[first_paren:])
            and re.search(r"[A-Za-z_]\w*\s*$", d[:first_paren])):
        return "prototype"
    return "object"


def mutable_file_scope_objects(text: str) -> list[str]:
    """File-scope objects that are not `static const` all the way down (a `static const
    double *p` is a writable pointer)."""
    bad = []
    for kind, d in file_scope_declarations(text):
        if kind != "object":
            continue
        if not re.match(r"static\s+const\b", d) or re.search(r"\*(?!\s*const\b)", d):
            bad.append(d)
    return bad


ALLOC = re.compile(r"\b(malloc|calloc|realloc)\b|\bfree\s*\(")


def writable_symbols(obj: Path) -> list[str]:
    """Symbols nm places in writable data (.data, .bss and their small-data variants)."""
    proc = subprocess.run([NM, str(obj)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    bad = []
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[1] in WRITABLE_NM_TYPES:
            bad.append(f"{parts[1]} {parts[2]}")
    return bad


PLANTED = """
#include <stdlib.h>
/* static double in_comment; */
typedef struct { double a[3]; int n; } box_t;
struct tag { int x; };
static const double table[3] = {1.0, 2.0, 3.0};
static const double *const fixed = table;
static const char *const name = "a;b{c";
static double counter;
int exported = 3;
static const double *cursor = table;
static int (*hook)(void);
static int f(int x);
double g(const double *v, int n);
static int f(int x) { static int calls; calls += x; return calls; }
double g(const double *v, int n) { int i; double s = 0; for (i = 0; i < n; ++i) s += v[i];
    { double *p = malloc(sizeof *p); free(p); } return s + table[0] + *fixed + (double)f(n)
    + (double)name[0] + counter + (double)exported + *cursor + (hook ? 1.0 : 0.0); }
"""


def test_declaration_scanner_on_planted_source():
    kinds = file_scope_declarations(PLANTED)
    assert [k for k, _ in kinds] == ["type", "type", "object", "object", "object", "object",
                                     "object", "object", "object", "prototype", "prototype",
                                     "function", "function"]
    assert mutable_file_scope_objects(PLANTED) == [
        "static double counter", "int exported = 3", "static const double *cursor = table",
        "static int (*hook)(void)"]
    assert sorted({m.group(0) for m in ALLOC.finditer(_strip_c(PLANTED))}) == ["free(", "malloc"]


@needs_nm
def test_nm_check_sees_planted_writable_data(tmp_path):
    src = tmp_path / "planted.c"
    src.write_text(PLANTED)
    _gcc(["-std=c99", "-O0", "-c", str(src), "-o", "planted.o"], tmp_path)
    names = {s.split()[1].split(".")[0] for s in writable_symbols(tmp_path / "planted.o")}
    # counter, cursor, hook: .bss/.data locals; exported: global .data; calls: function static.
    # (The const pointers fixed and name need relocations under PIE and go to .data.rel.ro,
    # which nm also calls 'd': the check is conservative about pointer tables.)
    assert {"counter", "exported", "cursor", "hook", "calls"} <= names
    assert "table" not in names


@pytest.mark.parametrize("spec", IDS)
def test_generated_source_has_no_allocation_and_no_mutable_globals(generated, spec):
    c_dir, name = _c_dir(generated, spec)
    text = (c_dir / f"{name}.c").read_text()
    assert ALLOC.findall(text) == []
    assert mutable_file_scope_objects(text) == []
    kinds = [k for k, _ in file_scope_declarations(text)]
    # the public API is there as definitions: the scanner really walked the file
    assert kinds.count("function") >= 12


@needs_nm
@pytest.mark.parametrize("opt", ["-O0", "-O2"])
@pytest.mark.parametrize("spec", IDS)
def test_generated_object_has_no_writable_data(generated, spec, opt, tmp_path):
    c_dir, name = _c_dir(generated, spec)
    obj = tmp_path / f"{name}.o"
    _gcc([*STRICT, opt, "-c", str(c_dir / f"{name}.c"), "-o", str(obj)], tmp_path)
    assert writable_symbols(obj) == []
    proc = subprocess.run([NM, "--defined-only", str(obj)], capture_output=True, text=True)
    assert f" T {name}_controller_step" in proc.stdout


# ---------------------------------------------------------------------------------------
# Sanitizers and valgrind

BUGGY = """
#include <limits.h>
#include <stdio.h>
#include <stdlib.h>
int main(int argc, char **argv)
{
    int a[3] = {1, 2, 3};
    int *p = a;
    volatile int i = 3, big = INT_MAX;
    (void)argv;
    if (argc == 2) { printf("%d\\n", big + argc); return 0; }       /* signed overflow */
    if (argc == 3) { p = malloc(sizeof *p); *p = 1; return 0; }       /* leak */
    printf("%d\\n", p[i]);                                           /* stack overflow by one */
    return 0;
}
"""


@needs_gcc
def test_sanitizer_check_fires_on_planted_bugs(tmp_path):
    (tmp_path / "buggy.c").write_text(BUGGY)
    _gcc([*SAN_FLAGS, "buggy.c", "-o", "buggy"], tmp_path)
    # ASan alone (UBSan's object-size check would otherwise stop the same read first)
    _gcc([*SAN_FLAGS, "-fno-sanitize=undefined", "buggy.c", "-o", "buggy_asan"], tmp_path)
    runs = {"overflow": _run(tmp_path / "buggy_asan", SAN_ENV),
            "overflow, both": _run(tmp_path / "buggy", SAN_ENV),
            "signed": _run(tmp_path / "buggy", SAN_ENV, args=["x"]),
            "leak": _run(tmp_path / "buggy", SAN_ENV, args=["x", "y"])}
    for what, proc in runs.items():
        assert proc.returncode != 0 and SAN_REPORT.search(proc.stderr), what
    assert "stack-buffer-overflow" in runs["overflow"].stderr
    assert "signed integer overflow" in runs["signed"].stderr
    assert "detected memory leaks" in runs["leak"].stderr


def _build_selftest(c_dir: Path, name: str, work: Path, flags: list[str]) -> Path:
    _gcc([*flags, str(c_dir / f"{name}.c"), str(c_dir / f"test_{name}.c"), f"-I{c_dir}",
          "-o", f"test_{name}", "-lm"], work)
    return work / f"test_{name}"


def _selftest_count(stdout: str) -> int:
    m = SELFTEST_OK.search(stdout)
    assert m, f"self-test did not report '<n> passed, 0 failed':\n{stdout}"
    return int(m.group(1))


@needs_gcc
@pytest.mark.parametrize("spec", IDS)
def test_selftest_clean_under_asan_ubsan(generated, spec, tmp_path):
    c_dir, name = _c_dir(generated, spec)
    exe = _build_selftest(c_dir, name, tmp_path, SAN_FLAGS)
    proc = _run(exe, SAN_ENV)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not SAN_REPORT.search(proc.stdout + proc.stderr), proc.stderr
    assert _selftest_count(proc.stdout) > 10


@needs_valgrind
def test_valgrind_check_fires_on_planted_bug(tmp_path):
    (tmp_path / "uninit.c").write_text(
        "#include <stdio.h>\n#include <stdlib.h>\n"
        "int main(void) { int *p = malloc(4 * sizeof *p); int r = p[2] > 0; "
        "printf(\"%d\\n\", r); return 0; }\n")
    _gcc(["-std=c99", "-O0", "-g", "uninit.c", "-o", "uninit"], tmp_path)
    proc = _run(tmp_path / "uninit", prefix=[VALGRIND, "--error-exitcode=3", "--leak-check=full"])
    assert proc.returncode == 3
    assert "uninitialised value" in proc.stderr and "definitely lost" in proc.stderr
    assert "ERROR SUMMARY: 0 errors" not in proc.stderr


@needs_valgrind
@pytest.mark.parametrize("spec", IDS)
def test_selftest_clean_under_valgrind(generated, spec, tmp_path):
    c_dir, name = _c_dir(generated, spec)
    exe = _build_selftest(c_dir, name, tmp_path, STRICT + ["-O0", "-g"])
    proc = _run(exe, prefix=[VALGRIND, "--error-exitcode=3", "--leak-check=full"])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "ERROR SUMMARY: 0 errors from 0 contexts (suppressed: 0 from 0)" in proc.stderr, proc.stderr
    assert _selftest_count(proc.stdout) > 10
