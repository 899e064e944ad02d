"""Shared by the input-limit and fault tests: compile a spec once, load its Python module
and its C library (ctypes), and the exact quaternion plant of examples/quadrotor_demo.py."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SPECS = Path(__file__).resolve().parent / "specs"
sys.path.insert(0, str(ROOT / "examples"))
from quadrotor_demo import flow  # noqa: E402,F401  (the exact plant, checked against cvodes in test_closed_loop)

import buildcache  # noqa: E402
from gdnmpc_gen import program  # noqa: E402
from gdnmpc_gen.emit import cbuild  # noqa: E402
from gdnmpc_gen.spec import load_spec, load_spec_text  # noqa: E402


def load_python(path: Path, tag: str = ""):
    spec = importlib.util.spec_from_file_location(path.stem + tag, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Generated:
    """A compiled spec: .py (module), .c (CModule), .program (the IR), .out (DIR, read only:
    built once per run by tests/buildcache.py and shared)."""

    def __init__(self, spec_path: Path, out: Path | None = None, text: str | None = None):
        out = buildcache.compiled(spec_path, text)
        spec_path = buildcache.spec_path(out, spec_path)
        model = load_spec(spec_path)
        self.model, self.name, self.out = model, model.name, out
        self.program = program.build(model)
        self.py = load_python(out / "python" / f"{model.name}.py", "_" + out.parent.name)
        self.c = cbuild.CModule(buildcache.shared_lib(out / "c", model.name), out / "c", model.name)


def compile_spec(tmp_path_factory, stem: str, replace: tuple[tuple[str, str], ...] = ()) -> Generated:
    """tests/specs/<stem>.yaml (with text replacements, e.g. anti_windup off) compiled."""
    path = SPECS / f"{stem}.yaml"
    text = path.read_text()
    for a, b in replace:
        assert a in text, a
        text = text.replace(a, b)
    return Generated(path, None, text if replace else None)


def roll_quaternion(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def roll_angle(q) -> float:
    q0, q1, q2, q3 = q
    return math.atan2(2 * (q0 * q1 + q2 * q3), 1 - 2 * (q1 * q1 + q2 * q2))


__all__ = ["Generated", "compile_spec", "flow", "load_spec", "load_spec_text", "roll_angle", "roll_quaternion"]
