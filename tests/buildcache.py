"""Compile a spec (and build its C library) once per test run, shared by every test and
every pytest-xdist worker: much of the suite's time was the same specs compiled again in
each file. What it returns is read only: a test that changes files copies them first
(`copy_out`). Keyed by the spec's file name and text, so a changed text is another build.

conftest.py points it at the run's temporary folder (under xdist the parent of the
workers' own, with a file lock per entry); used from a script it takes a fresh one."""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import shutil
import tempfile
import warnings
from pathlib import Path

try:
    import fcntl
except ImportError:   # no flock: every worker builds its own copy (still correct)
    fcntl = None

_root: Path | None = None


def configure(root: Path) -> None:
    global _root
    root.mkdir(parents=True, exist_ok=True)
    _root = root


def _base() -> Path:
    if _root is None:
        configure(Path(tempfile.mkdtemp(prefix="gdnmpc-buildcache-")))
    return _root


@contextlib.contextmanager
def _locked(name: str):
    if fcntl is None:
        yield
        return
    with open(_base() / f"{name}.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _key(*parts: str) -> str:
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


def compiled(spec: Path, text: str | None = None) -> Path:
    """DIR of `gdnmpc-gen compile` of spec (with its text replaced by `text`: written
    beside the output, named as the spec). Warnings compile gave are in `notes(DIR)`."""
    from gdnmpc_gen import compiler
    spec = Path(spec).resolve()
    src = spec.read_text() if text is None else text
    # a spec is self-contained: what compile writes depends on its file name and text only
    entry = f"{spec.stem}-{_key(spec.name, src)}"
    out = _base() / entry / "out"
    with _locked(entry):
        if not (out / "manifest.json").is_file():
            path = spec
            if text is not None:
                path = _base() / entry / spec.name
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
            with warnings.catch_warnings(record=True) as seen:
                warnings.simplefilter("always")
                compiler.compile_spec(path, out)
            (_base() / entry / "warnings.json").write_text(json.dumps(
                [[w.category.__module__, w.category.__qualname__, str(w.message)] for w in seen]))
    return out


def notes(out: Path) -> list[tuple[str, str]]:
    """(category name, message) of each warning the compile of `out` gave."""
    rows = json.loads((Path(out).parent / "warnings.json").read_text())
    return [(f"{m}.{q}", msg) for m, q, msg in rows]


def spec_path(out: Path, spec: Path) -> Path:
    """The spec file `out` was compiled from (the replaced text's copy, if any)."""
    copy = Path(out).parent / Path(spec).name
    return copy if copy.is_file() else Path(spec).resolve()


def shared_lib(c_dir: Path, name: str, cc: str = "gcc", use_float: bool = False,
               opt: str = "-O2") -> ctypes.CDLL:
    """cbuild.build_shared of c_dir, built once per run (loaded in each process)."""
    from gdnmpc_gen.emit import cbuild
    c_dir = Path(c_dir).resolve()
    entry = f"lib-{name}-{_key(str(c_dir), cc, str(use_float), opt)}"
    work = _base() / entry
    lib = work / f"lib{name}_{Path(cc).name}_{'f' if use_float else 'd'}.so"
    with _locked(entry):
        if not lib.is_file():
            cbuild.build_shared(c_dir, name, cc=cc, use_float=use_float, workdir=work, opt=opt)
    return ctypes.CDLL(str(lib))


def copy_out(out: Path, dest: Path) -> Path:
    """A writable copy of a compiled DIR."""
    shutil.copytree(out, dest)
    return dest
