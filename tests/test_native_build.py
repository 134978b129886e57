"""The optional compiled build (formation_sil_native, setup.py): used only when it matches
its sources, and bit for bit the same as the pure-Python sources."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path

import pytest

import formation_sil_native as native

ROOT = Path(__file__).resolve().parents[1]
EXT = EXTENSION_SUFFIXES[0]


def _fake_build(root: Path) -> None:
    """A tree with every hashed package, an extension file per compiled module and a manifest."""
    for package in native.HASHED_PACKAGES:
        (root / package).mkdir(parents=True, exist_ok=True)
        (root / package / "__init__.py").write_text("", encoding="utf-8")
    for module in native.COMPILED:
        native.source_path(module, root).write_text(f"NAME = {module!r}\n", encoding="utf-8")
    for module in native.COMPILED:
        package, name = module.rsplit(".", 1)
        (root / package / (name + EXT)).write_bytes(b"")
    manifest = {"compiler": "mypyc", "modules": list(native.COMPILED), "sources": native.source_hashes(root)}
    (root / native.MANIFEST_NAME).write_text(json.dumps(manifest), encoding="utf-8")


def test_a_build_that_matches_its_sources_is_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native.PURE_PYTHON_ENV, raising=False)
    _fake_build(tmp_path)
    assert native.check_build(tmp_path) is None
    assert native.stray_extensions(tmp_path) == ()


def test_an_edit_after_the_build_means_the_sources_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native.PURE_PYTHON_ENV, raising=False)
    # A module that is not compiled but that compiled code imports counts too.
    (tmp_path / "protocols").mkdir()
    (tmp_path / "protocols" / "neighbour.py").write_text("CHANGED = False\n", encoding="utf-8")
    _fake_build(tmp_path)
    assert native.check_build(tmp_path) is None
    (tmp_path / "protocols" / "neighbour.py").write_text("CHANGED = True\n", encoding="utf-8")
    reason = native.check_build(tmp_path)
    assert reason is not None and "protocols/neighbour.py" in reason and "reinstall" in reason
    (tmp_path / "protocols" / "neighbour.py").unlink()
    assert "protocols/neighbour.py" in (native.check_build(tmp_path) or "")  # a deleted source too


def test_a_change_to_the_list_of_compiled_modules_means_the_sources_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native.PURE_PYTHON_ENV, raising=False)
    listing = tmp_path / "formation_sil_native.py"
    listing.write_text('COMPILED = ("firmware_py.law",)\n', encoding="utf-8")
    _fake_build(tmp_path)
    assert native.check_build(tmp_path) is None
    listing.write_text('COMPILED = ("firmware_py.law", "plant.model")\n', encoding="utf-8")
    assert "formation_sil_native.py" in (native.check_build(tmp_path) or "")


@pytest.mark.parametrize("damage, expected", [
    ("manifest", "no valid formation_sil_native.json beside the compiled modules"),
    ("garbled", "no valid formation_sil_native.json beside the compiled modules"),
    ("one extension", "incomplete compiled build (no extension module for firmware_py.law)"),
    ("every extension", "not compiled at install"),
    ("environment", "FORMATION_SIL_PURE_PYTHON is set"),
])
def test_anything_short_of_a_whole_matching_build_means_the_sources_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: str, expected: str) -> None:
    monkeypatch.delenv(native.PURE_PYTHON_ENV, raising=False)
    _fake_build(tmp_path)
    if damage == "manifest":
        (tmp_path / native.MANIFEST_NAME).unlink()
    elif damage == "garbled":
        (tmp_path / native.MANIFEST_NAME).write_text("{", encoding="utf-8")
    elif damage == "one extension":
        (tmp_path / "firmware_py" / ("law" + EXT)).unlink()
    elif damage == "every extension":
        for extension in tmp_path.glob(f"*/*{EXT}"):
            extension.unlink()
    else:
        monkeypatch.setenv(native.PURE_PYTHON_ENV, "1")
    assert native.check_build(tmp_path) == expected


def test_an_extension_left_by_an_older_build_is_never_imported(tmp_path: Path) -> None:
    _fake_build(tmp_path)
    (tmp_path / "protocols" / "can_codec.py").write_text("", encoding="utf-8")
    (tmp_path / "protocols" / ("can_codec" + EXT)).write_bytes(b"")
    assert native.stray_extensions(tmp_path) == ("protocols.can_codec",)


def _run(code: str, pure: bool) -> str:
    env = {key: value for key, value in os.environ.items() if key != native.PURE_PYTHON_ENV}
    if pure:
        env[native.PURE_PYTHON_ENV] = "1"
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True,
                          capture_output=True, text=True, timeout=120).stdout


def test_the_switch_loads_every_compiled_module_from_its_source() -> None:
    code = ("import importlib, formation_sil_native as n\n"
            "print(n.status())\n"
            "print(*[importlib.import_module(m).__file__ for m in n.COMPILED])\n")
    status, files = _run(code, pure=True).splitlines()
    assert status == "pure Python (FORMATION_SIL_PURE_PYTHON is set)"
    assert [Path(f).suffix for f in files.split()] == [".py"] * len(native.COMPILED)


_DIGESTS = """
import hashlib, formation_sil_native as n
from firmware_py.controllers import ControllerKind
from hil.inprocess import run_inprocess
from runtime.scenario import load_scenario
print(n.status())
for kind, seconds in ((ControllerKind.FUZZY_DSC, 3.0), (ControllerKind.DSC_NONADAPTIVE, 1.0),
                      (ControllerKind.DESAI_LPSI, 1.0)):
    run = run_inprocess(load_scenario(None).with_overrides(controller=kind, duration_s=seconds), progress=False)
    digests = [f["output_digest"] for f in run.firmware_stats]
    print(kind.value, hashlib.sha256(run.truth.tobytes()).hexdigest(), *digests)
"""


@pytest.mark.slow
def test_compiled_and_pure_python_give_the_same_ground_truth_bit_for_bit() -> None:
    compiled = _run(_DIGESTS, pure=False).splitlines()
    if not compiled[0].startswith("compiled"):
        pytest.skip(f"this install runs {compiled[0]}")
    pure = _run(_DIGESTS, pure=True).splitlines()
    assert pure[0].startswith("pure Python")
    assert compiled[1:] == pure[1:]
    assert len(compiled) == 4 and all(len(line.split()) == 2 + 5 for line in compiled[1:])
