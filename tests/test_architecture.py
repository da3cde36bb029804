"""The import rules of docs/architecture.md, enforced by walking every module's imports with
``ast`` (lazy imports inside functions included). The second half shows that the check fails
when a rule is broken: it breaks each rule on purpose, in a copy of the real package and in a
small made-up one, and expects the checker to name the offending import."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "uavid3d"

# Group of each top-level module or sub-package (docs/architecture.md, "Layers").
GROUPS = {
    **dict.fromkeys(("errors", "versions", "camera", "project", "metrics", "align", "store",
                        "records", "logs"), "core"),
    **{g: g for g in ("geo", "ground", "mvs", "builder", "scaling", "data", "models", "bench",
                      "synth", "perf", "demo", "cli")},
    "__main__": "cli",
}
CORE = {"core"}
TOP = {"core", "geo", "ground", "mvs", "builder", "scaling", "data", "models", "bench", "synth",
       "perf", "demo"}
# What each group may import (its own group is always allowed).
ALLOWED = {
    "core": CORE,
    "geo": CORE,
    "ground": CORE,
    "mvs": CORE | {"geo"},
    "builder": CORE | {"geo", "mvs"},
    "scaling": CORE | {"geo", "ground"},
    "data": CORE,
    "models": CORE,
    "bench": CORE | {"geo", "ground", "scaling", "data", "models"},
    "synth": CORE | {"geo"},
    "perf": TOP,
    "demo": TOP,
    "cli": TOP | {"cli"},
}


def group_of(module: str, package: str = "uavid3d") -> str | None:
    """``uavid3d.scaling.base`` -> ``scaling``; the package itself (``__init__``) is core."""
    parts = module.split(".")
    if parts[0] != package:
        return None
    if len(parts) == 1:
        return "core"
    return GROUPS.get(parts[1], f"unplaced:{parts[1]}")


def module_name(path: Path, root: Path, package: str) -> str:
    rel = path.relative_to(root).with_suffix("").parts
    if rel[-1] == "__init__":
        rel = rel[:-1]
    return ".".join((package, *rel))


def imported_modules(path: Path, name: str, package: str) -> list[tuple[int, str]]:
    """(line, absolute module) for every import of ``package`` in the file, at any depth."""
    is_pkg = path.name == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if node.module is None:  # `from .. import synth` names a sub-package, `from ..
                # import PROTOCOL_VERSION` an attribute of the package itself
                where = path.parents[node.level - 1]
                out += [(node.lineno, f"{mod}.{a.name}" if (where / a.name).is_dir()
                         or (where / f"{a.name}.py").exists() else mod) for a in node.names]
            else:
                out.append((node.lineno, mod))
    return [(ln, m) for ln, m in out if m == package or m.startswith(package + ".")]


def violations(root: Path, package: str = "uavid3d") -> list[str]:
    """Every import that breaks the layer rules, as ``file:line: group -> group (module)``."""
    found = []
    for path in sorted(root.rglob("*.py")):
        name = module_name(path, root, package)
        src = group_of(name, package)
        if src is None or src.startswith("unplaced:"):
            found.append(f"{path.relative_to(root)}: module in no layer ({src}); add it to "
                         "GROUPS and docs/architecture.md")
            continue
        for line, target in imported_modules(path, name, package):
            dst = group_of(target, package)
            if dst != src and dst not in ALLOWED[src]:
                found.append(f"{path.relative_to(root)}:{line}: {src} -> {dst} ({target})")
    return found


def test_package_follows_the_import_rules():
    assert violations(PACKAGE_DIR) == []


def test_every_group_is_documented():
    doc = (PACKAGE_DIR.parent / "docs" / "architecture.md").read_text()
    for g in set(GROUPS.values()) - {"core"}:
        assert f"`uavid3d.{g}`" in doc, g
    for core in (k for k, v in GROUPS.items() if v == "core"):
        assert f"`{core}`" in doc, core


# -- the check fails when a rule is broken ----------------------------------------------------

def _copy_package(tmp_path: Path) -> Path:
    dst = tmp_path / "uavid3d"
    shutil.copytree(PACKAGE_DIR, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


@pytest.mark.parametrize("file, line, expect", [
    # a method reaching for the synthetic world, lazily inside a function
    ("scaling/__init__.py", "def _f():\n    from ..synth import generate\n", "scaling -> synth"),
    # the loader importing the builder with an absolute import
    ("data/__init__.py", "import uavid3d.builder.pipeline\n", "data -> builder"),
    # a core module importing a higher layer
    ("metrics.py", "from .geo import tiles\n", "core -> geo"),
    # library code importing the command line
    ("bench/__init__.py", "from ..cli import main\n", "bench -> cli"),
    # `from .. import synth` names the sub-package, not an attribute
    ("builder/__init__.py", "from .. import synth\n", "builder -> synth"),
])
def test_breaking_a_rule_in_the_real_package_is_caught(tmp_path, file, line, expect):
    root = _copy_package(tmp_path)
    target = root / file
    target.write_text(target.read_text() + "\n" + line)
    found = violations(root)
    assert len(found) == 1 and found[0].startswith(file) and expect in found[0], found


def test_a_module_outside_every_layer_is_reported(tmp_path):
    root = _copy_package(tmp_path)
    (root / "helpers.py").write_text("X = 1\n")
    assert violations(root) == ["helpers.py: module in no layer (unplaced:helpers); add it to "
                                "GROUPS and docs/architecture.md"]


def test_relative_imports_resolve_like_python(tmp_path):
    """A made-up package: the checker resolves relative imports as Python does, and `from .
    import name` names a submodule only where that module exists."""
    pkg = tmp_path / "uavid3d"
    (pkg / "scaling").mkdir(parents=True)
    for f in ("__init__.py", "store.py", "camera.py", "scaling/common.py"):
        (pkg / f).write_text("")
    (pkg / "scaling" / "__init__.py").write_text("from . import base\nfrom .. import store\n")
    (pkg / "scaling" / "base.py").write_text(
        "import numpy\nfrom . import common\nfrom ..camera import Camera\n"
        "def f():\n    from ..synth.world import World\n")
    got = imported_modules(pkg / "scaling" / "base.py", "uavid3d.scaling.base", "uavid3d")
    assert got == [(2, "uavid3d.scaling.common"), (3, "uavid3d.camera"), (5, "uavid3d.synth.world")]
    got = imported_modules(pkg / "scaling" / "__init__.py", "uavid3d.scaling", "uavid3d")
    assert got == [(1, "uavid3d.scaling.base"), (2, "uavid3d.store")]
    assert violations(pkg) == ["scaling/base.py:5: scaling -> synth (uavid3d.synth.world)"]


# -- sizes: a module a reader can hold, functions that read as named steps ---------------------
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 500, 80


def oversized(root: Path) -> list[str]:
    """Modules over MAX_MODULE_LINES and functions over MAX_FUNCTION_LINES lines."""
    found = []
    for path in sorted(root.rglob("*.py")):
        src = path.read_text()
        if src.count("\n") > MAX_MODULE_LINES:
            found.append(f"{path.relative_to(root)}: {src.count(chr(10))} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name}: {n} lines")
    return found


def test_modules_and_functions_stay_readable(tmp_path):
    assert oversized(PACKAGE_DIR) == []
    root = _copy_package(tmp_path)
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    (root / "long_one.py").write_text(f"def _long():\n{body}")
    (root / "big_one.py").write_text("X = 1\n" * (MAX_MODULE_LINES + 1))
    assert oversized(root) == [f"big_one.py: {MAX_MODULE_LINES + 1} lines",
                               f"long_one.py:1 _long: {MAX_FUNCTION_LINES + 1} lines"]
