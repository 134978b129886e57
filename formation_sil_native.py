"""Which modules are compiled with mypyc at install, and whether this process runs them.

The control law, the estimator and the CAN frame handling are plain Python
(the sources are the reference, and what the tests read). ``setup.py``
also compiles the modules in :data:`COMPILED` with mypyc, a well-kept
compiler for type-annotated Python (it compiles mypy itself), which makes
the in-process run about 1.5x faster; see the README. The compiled
modules run the same code: the test suite passes against either build,
and ``tests/test_native_build.py`` checks that both give the same ground
truth bit for bit.

A compiled module is used only if it was built from exactly the sources
in the tree: at build time ``setup.py`` records the SHA-256 of every
source of the compiled packages (and of the packages they import, and of
this file) in :data:`MANIFEST_NAME`; :func:`install`, called first thing by the
packages that hold compiled modules, compares them. If a source changed
since the build (an edit after ``pip install -e .``), if there is no
manifest, or if ``FORMATION_SIL_PURE_PYTHON`` is set to anything but
``0`` or the empty string, every module of :data:`COMPILED` is loaded from
its ``.py`` source instead: all or none, since compiled modules call each
other directly. No I/O beyond reading the sources and the manifest.
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

COMPILED: tuple[str, ...] = (
    "firmware_py.barrier",
    "firmware_py.baselines",
    "firmware_py.can_frames",
    "firmware_py.controllers",
    "firmware_py.estimator",
    "firmware_py.firmware",
    "firmware_py.fuzzy",
    "firmware_py.geometry",
    "firmware_py.law",
    "firmware_py.paths",
    "firmware_py.vesc_frames",
    "plant.driver",
    "plant.vesc",
    "protocols.busload",
)
"""Modules ``setup.py`` compiles: the per-tick pure maths and protocol state."""

HASHED_PACKAGES: tuple[str, ...] = ("firmware_py", "plant", "protocols")
"""Packages whose sources the compiled build depends on (compiled, or imported by them)."""

MANIFEST_NAME = "formation_sil_native.json"
PURE_PYTHON_ENV = "FORMATION_SIL_PURE_PYTHON"

ROOT = Path(__file__).resolve().parent
"""Where the packages sit: the project root (editable install) or site-packages."""

_status: str | None = None


def source_path(module: str, root: Path = ROOT) -> Path:
    return root.joinpath(*module.split(".")).with_suffix(".py")


def source_hashes(root: Path = ROOT) -> dict[str, str]:
    """SHA-256 of every ``.py`` file of :data:`HASHED_PACKAGES`, and of this file (which lists
    what is compiled), by path relative to ``root``."""
    paths = [path for package in HASHED_PACKAGES for path in sorted((root / package).glob("*.py"))]
    paths.append(root / Path(__file__).name)
    return {path.relative_to(root).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
            for path in paths if path.is_file()}


def pure_python_requested() -> bool:
    return os.environ.get(PURE_PYTHON_ENV, "") not in ("", "0")


def compiled_file(module: str, root: Path = ROOT) -> Path | None:
    """The extension module file of ``module`` under ``root``, if there is one."""
    folder = root.joinpath(*module.split(".")[:-1])
    name = module.rsplit(".", 1)[-1]
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        if (folder / (name + suffix)).is_file():
            return folder / (name + suffix)
    return None


def check_build(root: Path = ROOT) -> str | None:
    """None if the compiled modules under ``root`` match their sources, else why not."""
    if pure_python_requested():
        return f"{PURE_PYTHON_ENV} is set"
    missing = [module for module in COMPILED if compiled_file(module, root) is None]
    if len(missing) == len(COMPILED):
        return "not compiled at install"
    if missing:
        return f"incomplete compiled build (no extension module for {', '.join(missing)})"
    try:
        recorded = json.loads((root / MANIFEST_NAME).read_text(encoding="utf-8"))["sources"]
    except (OSError, ValueError, KeyError, TypeError):
        return f"no valid {MANIFEST_NAME} beside the compiled modules"
    current = source_hashes(root)
    changed = sorted(path for path, digest in current.items() if recorded.get(path) != digest)
    changed += sorted(set(recorded) - set(current))
    if changed:
        shown = ", ".join(changed[:3]) + (f" and {len(changed) - 3} more" if len(changed) > 3 else "")
        return f"sources changed since the compiled build ({shown}); reinstall to recompile"
    return None


def stray_extensions(root: Path = ROOT) -> tuple[str, ...]:
    """Modules of :data:`HASHED_PACKAGES` with an extension file but not in :data:`COMPILED`
    (left over from an older build that compiled more): never to be imported."""
    stray = []
    for package in HASHED_PACKAGES:
        for path in sorted((root / package).glob("*.py")):
            module = f"{package}.{path.stem}"
            if module not in COMPILED and compiled_file(module, root) is not None:
                stray.append(module)
    return tuple(stray)


class _SourceFinder(importlib.abc.MetaPathFinder):
    """Loads ``modules`` from their ``.py`` sources, never from an extension module beside them."""

    def __init__(self, root: Path, modules: Sequence[str]) -> None:
        self._root = root
        self._modules = frozenset(modules)

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in self._modules:
            return None
        return importlib.util.spec_from_file_location(fullname, source_path(fullname, self._root))


def install() -> str:
    """Decide, once per process, between the compiled modules and their sources; returns :func:`status`.

    Must run before any module of :data:`COMPILED` is imported (the packages
    holding them call it from their ``__init__``).
    """
    global _status
    if _status is None:
        reason = check_build()
        stray = stray_extensions()
        if reason is None:
            _status = f"compiled (mypyc, {len(COMPILED)} modules)"
            if stray:
                sys.meta_path.insert(0, _SourceFinder(ROOT, stray))
        else:
            sys.meta_path.insert(0, _SourceFinder(ROOT, COMPILED + stray))
            _status = f"pure Python ({reason})"
            if reason.startswith("sources changed"):
                warnings.warn(f"formation-sil: running the pure-Python sources, {reason}", stacklevel=2)
    return _status


def status() -> str:
    """Which build this process runs, e.g. ``compiled (mypyc, 11 modules)`` or ``pure Python (why)``."""
    return install()
