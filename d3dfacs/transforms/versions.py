"""The committed source digest of every pipeline step, so that changing what
a step computes without bumping its ``version`` fails a test.

A step's output fingerprint (:func:`d3dfacs.transforms.base.fingerprint`)
covers its name, ``version`` and parameters, not its code: a changed step
whose version stays the same would silently reuse outputs computed by the
old code. ``versions.json`` (beside this module) records, per step, its
version, the modules its digest covers and the SHA-256 of their normalised
source; ``tests/test_step_versions.py`` recomputes it.

What a step's digest covers
    The step's module and every module of this package it imports,
    transitively (lazy imports inside functions too), except the framework
    modules (:data:`FRAMEWORK`: how steps are run and recorded, not what they
    compute). So ``_register`` counts for the registration steps, and
    ``aam_tps`` for ``aam_dense``, which borrows its parameters.
What it ignores
    Comments, docstrings, blank lines and formatting: the source is parsed
    and each module's syntax tree serialised without positions, docstrings or
    empty fields (stable across Python 3.11-3.13). Code outside this package
    (``registration/``, ``geometry/``) is not covered.

After changing a step::

    python -m d3dfacs.transforms.versions --update

rewrites the table, and refuses while a changed step keeps its old version
(bump it; or, for a change that provably computes and stores the same
thing, pass ``--force`` and say why in the commit).
"""
from __future__ import annotations

import argparse
import ast
import hashlib
import json
import sys
from pathlib import Path
from typing import Mapping

PACKAGE_DIR = Path(__file__).resolve().parent
TABLE = PACKAGE_DIR / "versions.json"
#: Modules of this package no step's digest covers: they run and record
#: steps (base, registry, runner, provenance) or name this table (versions).
FRAMEWORK = frozenset({"base", "registry", "runner", "provenance", "versions"})
UPDATE_COMMAND = "python -m d3dfacs.transforms.versions --update"


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    """Remove the docstring of the module and of every class and function."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def _canonical(node) -> str:
    """A syntax tree as text: node types and fields, no positions, and no
    ``None``/empty fields (later Pythons add such fields, e.g. ``type_params``)."""
    if isinstance(node, ast.AST):
        fields = []
        for name in node._fields:
            value = getattr(node, name, None)
            if value is None or value == []:
                continue
            fields.append(f"{name}={_canonical(value)}")
        return f"{type(node).__name__}({', '.join(fields)})"
    if isinstance(node, list):
        return "[" + ", ".join(_canonical(v) for v in node) + "]"
    return repr(node)


def normalised_source(source: str) -> str:
    """The part of a module's source a digest covers (comments, docstrings
    and formatting left out)."""
    return _canonical(_strip_docstrings(ast.parse(source)))


def _local_imports(tree: ast.AST, known: set[str]) -> set[str]:
    """Modules of this package (names in ``known``) a module imports."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                found.add(node.module.split(".")[0])
            else:  # from . import x
                found.update(alias.name for alias in node.names)
    return found & known


def covered_modules(step_module: str, root: Path = PACKAGE_DIR) -> list[str]:
    """The step's module and the package modules it imports, transitively,
    without :data:`FRAMEWORK` (sorted names, no ``.py``)."""
    known = {p.stem for p in root.glob("*.py")} - FRAMEWORK - {"__init__"}
    seen, todo = set(), [step_module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo += sorted(_local_imports(ast.parse((root / f"{name}.py").read_text()), known))
    return sorted(seen)


def step_digest(step_module: str, root: Path = PACKAGE_DIR) -> tuple[list[str], str]:
    """``(covered modules, hex SHA-256)`` of a step module's normalised source."""
    modules = covered_modules(step_module, root)
    digest = hashlib.sha256()
    for name in modules:
        digest.update(f"{name}\n{normalised_source((root / f'{name}.py').read_text())}\n"
                      .encode())
    return modules, digest.hexdigest()


def current() -> dict[str, dict]:
    """``{step: {"version", "module", "modules", "sha256"}}`` of the registered steps."""
    from .registry import available, get_transform
    table = {}
    for name in available():
        module = type(get_transform(name)).__module__.rsplit(".", 1)[-1]
        modules, digest = step_digest(module)
        table[name] = {"version": str(get_transform(name).version), "module": module,
                       "modules": modules, "sha256": digest}
    return table


def read_table(path: Path = TABLE) -> dict[str, dict]:
    """The committed table (``{}`` when there is none yet)."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}


def problems(now: Mapping[str, Mapping], recorded: Mapping[str, Mapping]) -> list[str]:
    """One line per step whose source, version or presence differs from the table."""
    out = []
    for name in sorted(set(now) | set(recorded)):
        new, old = now.get(name), recorded.get(name)
        if old is None:
            out.append(f"step {name}: not in {TABLE.name}; run `{UPDATE_COMMAND}`")
        elif new is None:
            out.append(f"step {name}: in {TABLE.name} but no longer registered; "
                       f"run `{UPDATE_COMMAND}`")
        elif new["sha256"] != old["sha256"] and new["version"] == old["version"]:
            out.append(f"step {name} changed (modules {', '.join(new['modules'])}) but its "
                       f"version is still {new['version']}: bump its version and run "
                       f"`{UPDATE_COMMAND}`")
        elif new["version"] != old["version"] or new["modules"] != old["modules"]:
            out.append(f"step {name}: version {new['version']} (table {old['version']}), "
                       f"modules {new['modules']} (table {old['modules']}): "
                       f"run `{UPDATE_COMMAND}`")
    return out


def update(path: Path = TABLE, force: bool = False) -> list[str]:
    """Rewrite the table; refuses (returns the reasons) while a changed step
    keeps its old version, unless ``force``."""
    now, recorded = current(), read_table(path)
    unbumped = [name for name in now if name in recorded
                and now[name]["sha256"] != recorded[name]["sha256"]
                and now[name]["version"] == recorded[name]["version"]]
    if unbumped and not force:
        return [f"step {name} changed but its version is still {now[name]['version']}: bump it "
                "(or pass --force if it computes and stores exactly what it did)"
                for name in unbumped]
    path.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
    return []


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m d3dfacs.transforms.versions",
                                     description="Check or rewrite the step source digests.")
    parser.add_argument("--update", action="store_true", help=f"rewrite {TABLE.name}")
    parser.add_argument("--force", action="store_true",
                        help="with --update: accept a changed step whose version is unchanged")
    args = parser.parse_args(argv)
    lines = update(force=args.force) if args.update else problems(current(), read_table())
    for line in lines:
        print(line, file=sys.stderr)
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
