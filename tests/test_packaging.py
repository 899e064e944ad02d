"""The wheel carries the templates: an installed (not editable) package compiles a spec."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_ships_templates_and_compiles_outside_the_repo(tmp_path):
    pytest.importorskip("hatchling")
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                            "-q", "-w", str(wheels), str(ROOT)], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("gdnmpc_gen-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for t in ("templates/c/source.c.j2", "templates/c/header.h.j2", "templates/python/module.py.j2"):
        assert f"gdnmpc_gen/{t}" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)   # a pure-Python wheel unpacked is its installed layout
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import gdnmpc_gen, sys; assert gdnmpc_gen.__file__.startswith(sys.argv[1]), gdnmpc_gen.__file__;"
            "from gdnmpc_gen.compiler import compile_spec; compile_spec(sys.argv[2], sys.argv[3])")
    run = subprocess.run([sys.executable, "-c", code, str(site), str(ROOT / "specs" / "quadrotor_attitude.yaml"),
                          str(out)], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stderr
    # the installed package renders exactly what the repository's templates render
    golden = ROOT / "generated" / "quadrotor_attitude" / "c" / "quadrotor_attitude.c"
    assert (out / "c" / "quadrotor_attitude.c").read_bytes() == golden.read_bytes()
