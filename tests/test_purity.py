"""Pure maths imports no I/O (house style 1): checked on the source of every pure module."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"can", "zenoh", "pymavlink", "time", "os", "logging", "socket", "subprocess", "threading",
             "asyncio", "multiprocessing", "signal", "select", "random"}
# The process entry points and the Zenoh port are the I/O layer around the pure code.
IO_LAYER = {"process.py", "standalone.py", "neighbour_link.py", "mavlink_port.py"}


def _pure_files(package: str) -> list[Path]:
    return [p for p in sorted((ROOT / package).glob("*.py")) if p.name not in IO_LAYER]


PURE = [
    *_pure_files("firmware_py"),
    *_pure_files("plant"),
    ROOT / "protocols" / "can_layout.py",
    ROOT / "protocols" / "can_codec.py",
    ROOT / "protocols" / "vesc_codec.py",
    ROOT / "runtime" / "driver_profiles.py",
    ROOT / "protocols" / "neighbour.py",
    ROOT / "protocols" / "firmware_trace.py",
    ROOT / "protocols" / "busload.py",
    ROOT / "hil" / "metrics.py",
    ROOT / "hil" / "timing_verdict.py",
    ROOT / "runtime" / "faults.py",
    ROOT / "runtime" / "fleet.py",
    ROOT / "runtime" / "gain_design.py",
]


def _runtime_nodes(tree: ast.AST):  # noqa: ANN202
    """Every node except those under ``if TYPE_CHECKING:`` (annotations only, never imported)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            continue
        yield node
        yield from _runtime_nodes(node)


# pymavlink's generated dialect modules are a codec (like cantools for CAN); its
# connection layer (mavutil) is I/O.
CODEC_LIBRARIES = ("pymavlink.dialects",)


def _imports(path: Path) -> set[str]:
    """Top-level names of the modules a file imports at run time (codec libraries excluded)."""
    names = set()
    for node in _runtime_nodes(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            modules = [node.module] + ([f"{node.module}.{a.name}" for a in node.names]
                                       if node.module == "pymavlink" else [])
            if node.module == "pymavlink":
                modules = modules[1:]  # judge "from pymavlink import x" by x
        else:
            continue
        names.update(m.split(".")[0] for m in modules if not m.startswith(CODEC_LIBRARIES))
    return names


@pytest.mark.parametrize("path", PURE, ids=lambda p: str(p.relative_to(ROOT)))
def test_pure_module_imports_no_io(path: Path) -> None:
    bad = _imports(path) & FORBIDDEN
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("package", ["firmware_py", "plant", "protocols", "runtime"])
def test_the_processes_do_not_need_the_rig(package: str) -> None:
    """firmware_py, plant, protocols and runtime never reach into hil (the launcher/recorder
    layer): a firmware or a plant runs on its own, against a real bus, without the rig."""
    for path in sorted((ROOT / package).glob("*.py")):
        assert "hil" not in _imports(path), path
