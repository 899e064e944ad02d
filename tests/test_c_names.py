"""The short names of the generated .c (emit/c_names.py): a unity build of two controllers
compiles and links with strict flags and computes what each controller built alone
computes, the symbols keep their full prefix, and `expand` undoes the aliases."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from gdnmpc_gen import compiler, emit
from gdnmpc_gen.emit import c_names

ROOT = Path(__file__).resolve().parents[1]
SPECS = (ROOT / "specs" / "pendulum_newton.yaml", ROOT / "specs" / "damped_pendulum.yaml")
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O1"]


@pytest.fixture(scope="module")
def controllers(tmp_path_factory):
    """[(name, c directory, rendered files)] of the two controllers."""
    out = []
    for spec in SPECS:
        program = compiler.build_program(spec)
        files = emit.render(program)
        d = tmp_path_factory.mktemp(program.name)
        compiler.write_atomic(files, d)
        out.append((program.name, d / "c", files))
    return out


def _main(names, x) -> str:
    """A main() stepping each controller three times from x towards 0 and printing u."""
    lines = ["#include <stdio.h>", "int main(void)", "{"]
    for p in names:
        P = p.upper()
        lines += [f"    {{ {p}_controller_t c; {p}_real_t xm[{P}_NX] = {{ {x[0]!r}, {x[1]!r} }}, "
                  f"xr[{P}_NX] = {{ 0.0, 0.0 }}, u[{P}_NU]; int k;",
                  f"      if ({p}_controller_init(&c, NULL) != 0) return 1;",
                  "      for (k = 0; k < 3; ++k) {",
                  f"          if ({p}_controller_step(&c, xm, xr, u) < 0) return 2;",
                  '          printf("%.17g\\n", (double)u[0]);',
                  "      } }"]
    return "\n".join(lines + ["    return 0;", "}", ""])


def _run(cc, sources, includes, work: Path, exe: str) -> list[float]:
    cmd = [cc, *FLAGS, *(f"-I{d}" for d in includes), *map(str, sources), "-o", str(work / exe)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    out = subprocess.run([str(work / exe)], check=True, capture_output=True, text=True).stdout
    return [float(v) for v in out.split()]


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_unity_build_of_two_controllers_compiles_links_and_agrees(controllers, tmp_path, cc):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} is not installed")
    names = [n for n, _, _ in controllers]
    dirs = [d for _, d, _ in controllers]
    x = (0.3, -0.2)
    unity = tmp_path / "unity.c"
    unity.write_text("".join(f'#include "{d / (n + ".c")}"\n' for n, d in zip(names, dirs)) + _main(names, x))
    both = _run(cc, [unity], dirs, tmp_path, "unity")
    assert len(both) == 6
    # each controller alone (its own .c, compiled separately): the same numbers, bit for bit
    alone = []
    for n, d in zip(names, dirs):
        main = tmp_path / f"main_{n}.c"
        main.write_text(f'#include "{n}.h"\n' + _main([n], x))
        alone += _run(cc, [d / f"{n}.c", main], [d], tmp_path, f"alone_{n}")
    assert both == alone
    assert all(v != 0.0 for v in both)  # the steps did move the inputs (not an idle loop)
    # the object's symbols (-O0: nothing inlined) carry the full prefixes; no short name
    # reaches the linker
    subprocess.run([cc, *FLAGS[:-1], "-O0", "-c", *(f"-I{d}" for d in dirs), str(unity), "-o", str(tmp_path / "u.o")],
                   check=True, capture_output=True)
    if shutil.which("nm"):
        syms = subprocess.run(["nm", str(tmp_path / "u.o")], check=True, capture_output=True, text=True).stdout
        assert not re.search(r"\b(gd|GD)_\w+", syms)
        for n in names:
            assert re.search(rf"\bT {n}_controller_step\b", syms)
            assert re.search(rf"\bt {n}_copy\b", syms)  # a static helper, file-local, full name


def test_aliases_are_defined_after_the_header_and_undefined_at_the_end(controllers):
    name, _, files = controllers[0]
    src = files[f"c/{name}.c"].decode()
    defines = re.findall(r"^#define ((?:gd|GD)_\w+) (\w+)$", src, re.M)
    undefs = re.findall(r"^#undef ((?:gd|GD)_\w+)$", src, re.M)
    assert defines and [s for s, _ in defines] == undefs
    assert src.index(f'#include "{name}.h"') < src.index("#define ") and src.rstrip().endswith(f"#undef {undefs[-1]}")
    table = dict(defines)
    # the static helpers, the real type and the literal macro are among them, mapped by their suffix
    for short, full in (("gd_copy", f"{name}_copy"), ("gd_real_t", f"{name}_real_t"), ("GD_R", f"{name.upper()}_R")):
        assert table[short] == full
    code = re.sub(r"^#(?:define|undef) .*$", "", re.sub(r"/\*.*?\*/", "", src, flags=re.S), flags=re.M)
    assert f"{name}_real_t" not in code and f"{name.upper()}_R(" not in code  # every use written short
    # the public functions keep their names
    assert re.search(rf"^int {name}_controller_step\(", src, re.M)


def test_expand_restores_the_full_names():
    text = ('#include "m.h"\nstatic m_real_t m_copy(m_real_t *M_RESTRICT a, int n) { return M_R(1.0); }\n'
            'static m_real_t m_copy2(void);\n/* m_copy in a comment */\nconst char *s = "m_copy";\n'
            'int f(void) { m_real_t a[2]; (void)m_copy(a, 2); (void)m_copy(a, 2); (void)m_copy(a, 2);'
            ' (void)m_copy(a, 2); (void)m_copy(a, 2); (void)m_copy(a, 2); (void)m_copy(a, 2);'
            ' (void)m_copy(a, 2); (void)m_copy(a, 2); (void)m_copy(a, 2); (void)m_copy(a, 2);'
            ' return (int)(M_R(2.0) + M_R(3.0) + M_R(4.0) + M_R(5.0) + M_R(6.0) + M_R(7.0)); }\n')
    short = c_names.shorten(text, "m", "M")
    # a one-letter prefix: no alias saves more than its #define and #undef cost, so the
    # text stays as written
    assert short == text and c_names.aliases(text, "m", "M") == {}
    long = text.replace("m_", "my_controller_").replace("M_", "MY_CONTROLLER_").replace('"m.h"', '"my_controller.h"')
    short = c_names.shorten(long, "my_controller", "MY_CONTROLLER")
    # gd_copy: 11 uses x 11 bytes saved > 50 bytes of #define and #undef; the string and the
    # comment are left as written
    assert "#define GD_R MY_CONTROLLER_R" in short and "gd_copy(a, 2)" in short
    assert '"my_controller_copy"' in short and "/* my_controller_copy in a comment */" in short
    assert len(short) < len(long)
    assert c_names.expand(short).replace("\n/* short names of this file (#undef'd at its end): gd_x is <name>_x, "
                                         "GD_X is <NAME>_X */\n", "").rstrip("\n") == long.rstrip("\n")
