"""Build: the project is plain Python; this adds the optional mypyc compilation.

Everything else is in pyproject.toml. The modules listed in
``formation_sil_native.COMPILED`` are compiled with mypyc (the build
requirement in pyproject.toml brings it), and a manifest of the sources
they were built from is written beside them, so that a later edit makes
the packages fall back to the sources instead of running stale code.
Set ``FORMATION_SIL_PURE_PYTHON=1`` to install without compiling. If
compilation fails (no C compiler, say), the install goes on as pure
Python with a warning: the rig runs the same, only slower.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import formation_sil_native as native  # noqa: E402  (the one list of compiled modules)


class OptionalBuildExt(build_ext):
    """Compile if possible; on success, record the sources the extensions came from."""

    def run(self) -> None:
        # The manifest sits beside the packages (where the top-level group library goes). An
        # old one goes first: a build that fails half way must not vouch for what it left.
        root = Path(self.get_ext_fullpath("formation_sil_native")).parent
        manifest_path = root / native.MANIFEST_NAME
        manifest_path.unlink(missing_ok=True)
        for old_group in root.glob("*__mypyc.*"):  # an older build's shared library
            old_group.unlink()
        for module in native.stray_extensions(root):  # compiled by an older build, no longer listed
            stray = native.compiled_file(module, root)
            if stray is not None:
                stray.unlink()
        try:
            super().run()
        except Exception as error:  # noqa: BLE001  (any compiler failure: fall back to pure Python)
            self.warn(f"formation-sil: mypyc compilation failed ({error}); installing pure Python")
            return
        if not self.extensions:
            return
        manifest = {"compiler": "mypyc", "modules": list(native.COMPILED),
                    "sources": native.source_hashes(Path(__file__).resolve().parent)}
        manifest_path.parent.mkdir(parents=True, exist_ok=True)
        manifest_path.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")


def compiled_extensions() -> list:
    if native.pure_python_requested():
        return []
    try:
        from mypyc.build import mypycify
    except ImportError as error:
        print(f"formation-sil: mypyc not available ({error}); installing pure Python", file=sys.stderr)
        return []
    paths = [str(native.source_path(module, Path("."))) for module in native.COMPILED]
    try:
        return mypycify(paths, opt_level="3")
    except (Exception, SystemExit) as error:  # noqa: BLE001  (mypyc exits on a type error)
        print(f"formation-sil: mypyc refused the sources ({error!r}); installing pure Python", file=sys.stderr)
        return []


setup(ext_modules=compiled_extensions(), cmdclass={"build_ext": OptionalBuildExt})
