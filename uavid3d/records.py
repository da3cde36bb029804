"""Stage records: what makes a stage's output valid, shared by the builder's stage runner
(:mod:`uavid3d.builder.pipeline`) and the standalone MVS stage (:mod:`uavid3d.mvs.stage`).

A record is a JSON file written **last**, after the outputs are in place, holding a key (the
sha256 of everything the outputs depend on) and the sha256 of every output file. It is valid
while the key is unchanged and every output still has its checksum; so a kill at any point
leaves either a valid record or none.

The code part of a key is the source of the modules a stage runs, found by walking its
``uavid3d`` imports (lazy ones inside functions included, type-hint-only ones under ``if
TYPE_CHECKING:`` not) with :mod:`ast`: a hand-kept list would miss the imports added later.
"""

from __future__ import annotations

import ast
import hashlib
import json
from pathlib import Path

from . import __version__
from .store import atomic_write_json, sha256_file

__all__ = ["RECORD_VERSION", "digest", "output_files", "file_digests", "fingerprint", "imported_modules",
           "code_hash", "read_record", "changed_outputs", "write_record"]  # fmt: skip

RECORD_VERSION = 1
_ROOT = "uavid3d"
_PACKAGE = Path(__file__).resolve().parent


def digest(obj) -> str:
    """sha256 of a JSON-able object (keys sorted)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def output_files(d: Path, volatile: tuple[str, ...] = ()) -> dict[str, str]:
    """sha256 of every file under ``d``; hidden names (temp files, step markers) excluded,
    ``volatile`` ones only marked present and their SQLite side files (``-wal``, ``-shm``,
    ``-journal``: what any reader of the database leaves beside it) not listed."""
    out = {}
    if not d.is_dir():
        return out
    sidecars = {f"{v}{s}" for v in volatile for s in ("-wal", "-shm", "-journal")}
    for p in sorted(d.rglob("*")):
        rel = p.relative_to(d)
        if any(part.startswith(".") for part in rel.parts) or not p.is_file() or rel.as_posix() in sidecars:
            continue
        out[rel.as_posix()] = "present" if rel.as_posix() in volatile else sha256_file(p)
    return out


def file_digests(root: Path, rels) -> dict[str, str | None]:
    """sha256 of the named files under ``root`` (None for a missing one)."""
    return {rel: sha256_file(root / rel) if (root / rel).is_file() else None for rel in rels}


def fingerprint(paths: list[Path], base: Path | None) -> list:
    """Name, size and mtime of input files (hashing thousands of frames would cost more than
    it saves); names relative to ``base`` where they lie under it."""
    out = []
    for p in sorted(set(paths)):
        try:
            st = p.stat()
            rel = str(p.relative_to(base)) if base and p.is_relative_to(base) else str(p)
            out.append([rel, st.st_size, st.st_mtime_ns])
        except FileNotFoundError:
            out.append([str(p), None, None])
    return out


# -- code ------------------------------------------------------------------------------------
def _module_file(name: str) -> Path | None:
    """The source file of a ``uavid3d`` module, found on disk (nothing is imported)."""
    parts = name.split(".")[1:]
    cands = [_PACKAGE.joinpath(*parts, "__init__.py")]
    if parts:
        cands.insert(0, _PACKAGE.joinpath(*parts[:-1], parts[-1] + ".py"))
    return next((c for c in cands if c.is_file()), None)


def _ours(name: str) -> bool:
    return name == _ROOT or name.startswith(_ROOT + ".")


def _type_checking(node) -> bool:
    t = node.test
    return isinstance(node, ast.If) and (getattr(t, "id", None) == "TYPE_CHECKING" or getattr(t, "attr", None) == "TYPE_CHECKING")


def _nodes(tree):
    """Every node of ``tree`` except those under ``if TYPE_CHECKING:`` (imports for type
    hints only, never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        todo += [c for c in ast.iter_child_nodes(node) if not (isinstance(c, ast.If) and _type_checking(c))]


def _imports(name: str, path: Path) -> set[str]:
    """The ``uavid3d`` modules that module ``name`` imports anywhere in its source (functions
    included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in _nodes(ast.parse(path.read_bytes(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{anchor}.{base}" if base else anchor
            # ``from pkg import sub``: sub is a module of its own, else a name in pkg
            subs = {f"{base}.{a.name}" for a in node.names if _ours(base) and _module_file(f"{base}.{a.name}")}
            out |= subs if len(subs) == len(node.names) else subs | {base}
    return {m for m in out if _ours(m)}


def imported_modules(*roots: str) -> tuple[str, ...]:
    """``roots`` and every ``uavid3d`` module they import, transitively; sorted. A package's
    ``__init__`` counts where it is imported by name, not as the parent of a module (the
    builder's ``__init__`` imports the stage runner, which would make every stage hash every
    other)."""
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        path = _module_file(name)
        if path is not None:
            todo += sorted(_imports(name, path) - seen)
    return tuple(sorted(seen))


_CODE_CACHE: dict[str, str] = {}


def code_hash(modules: tuple[str, ...]) -> str:
    """sha256 over the uavid3d version and the source of ``modules``."""
    h = hashlib.sha256(__version__.encode())
    for m in sorted(modules):
        if m not in _CODE_CACHE:
            path = _module_file(m)
            _CODE_CACHE[m] = hashlib.sha256(path.read_bytes()).hexdigest() if path else ""
        h.update(f"{m}:{_CODE_CACHE[m]}".encode())
    return h.hexdigest()


# -- records ---------------------------------------------------------------------------------
def read_record(path: Path, key: str) -> tuple[str | None, dict | None]:
    """(None, record) when ``path`` holds a record of this version for ``key``, else
    (reason, None)."""
    if not path.exists():
        return "no record", None
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return "unreadable record", None
    if not isinstance(rec, dict) or rec.get("record_version") != RECORD_VERSION or rec.get("key") != key:
        return "inputs, parameters, code or tools changed", None
    return None, rec


def changed_outputs(want: dict, have: dict) -> str | None:
    """None when the output checksums match the record's, else a reason naming the first file."""
    if want == have:
        return None
    bad = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    return f"outputs changed or corrupt ({bad[0]}{' ...' if len(bad) > 1 else ''})"


def write_record(path: Path, key: str, outputs: dict, **fields) -> dict:
    """Write the record (atomically; call it after the outputs are in place) and return it."""
    record = {"record_version": RECORD_VERSION, **fields, "key": key, "outputs": outputs}
    atomic_write_json(path, record)
    return record
