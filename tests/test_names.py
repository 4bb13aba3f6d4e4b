"""One registry of names (d3dfacs.names): the transforms it lists exist, no
other module re-spells its lists or status values, and an unknown method or
step anywhere is a one-line error listing the known ones."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

import d3dfacs
from d3dfacs import names
from d3dfacs.cli import main
from d3dfacs.transforms import available, get_transform

PACKAGE = Path(d3dfacs.__file__).parent
STATUS_VALUES = {names.DONE, names.FAILED, names.BLOCKED, names.STALE, names.MISSING}


def test_registry_matches_the_registered_transforms():
    assert set(available()) == set(names.PIPELINE)
    for method in names.STEP2_METHODS:
        assert get_transform(method).name == method
    assert names.DEFAULT_METHOD in names.STEP2_METHODS
    assert set(names.METHOD_LABELS) == set(names.STEP2_METHODS)
    for step, kind in names.OUTPUT_KINDS.items():
        assert get_transform(step).name == step
        assert names.stage_name(f"{kind}_aam_tps") == f"{kind}:aam_tps"
        assert names.step_of(f"{kind}:aam_tps") == f"{kind}_aam_tps"


def _offences(tree: ast.AST) -> list[str]:
    """Comparisons with a status literal, and tuples/lists spelling two or
    more method names, outside d3dfacs/names.py."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for side in [node.left, *node.comparators]:
                if isinstance(side, ast.Constant) and side.value in STATUS_VALUES:
                    found.append(f"line {node.lineno}: compares with {side.value!r}")
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            spelled = [e.value for e in node.elts
                       if isinstance(e, ast.Constant) and e.value in names.STEP2_METHODS]
            if len(spelled) >= 2:
                found.append(f"line {node.lineno}: spells the method list {spelled}")
        if isinstance(node, ast.JoinedStr) and node.values:
            head = node.values[0]
            if (isinstance(head, ast.Constant) and isinstance(head.value, str)
                    and head.value in ("global_", "meshes_", "procrustes_", "model_")):
                found.append(f"line {node.lineno}: spells the output step {head.value!r}...")
    return found


def test_no_module_re_spells_the_registry():
    offences = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "names.py" and path.parent == PACKAGE:
            continue
        found = _offences(ast.parse(path.read_text(encoding="utf-8")))
        if found:
            offences[str(path.relative_to(PACKAGE))] = found
    assert not offences, offences


def test_the_scan_finds_a_planted_re_spelling():
    planted = ast.parse('METHODS = ("lk", "aam_tps")\nif row["status"] == "done": pass\n'
                        'step = f"global_{method}"\n')
    assert len(_offences(planted)) == 3


@pytest.fixture(scope="module")
def tiny_store(tiny_corpus, tmp_path_factory):
    from d3dfacs.ingest.ingest_raw import ingest
    url = tmp_path_factory.mktemp("names") / "store"
    ingest(tiny_corpus, url, workers=1, progress=False)
    return url


@pytest.mark.parametrize("argv, listed", [
    (["run", "{store}", "nosuch"], names.PIPELINE),
    (["run", "{store}", "sample_meshes", "--param", "method=nosuch", "--serial"],
     names.STEP2_METHODS),
    (["evaluate", "{store}", "--methods", "lk,nosuch", "--out", "{tmp}/report"],
     names.STEP2_METHODS),
    (["materialise", "{store}", "--stage", "meshes:nosuch", "--out", "{tmp}/out"],
     names.STEP2_METHODS),
    (["lineage", "{store}", "Joe/12", "nosuch"], ()),
])
def test_unknown_method_or_step_is_one_line_listing_the_known(argv, listed, tiny_store,
                                                               tmp_path, capsys):
    argv = [a.format(store=tiny_store, tmp=tmp_path) for a in argv]
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1 and "nosuch" in err, err
    for name in listed:
        assert name in err, (name, err)
