"""One provenance: one catalogue fingerprint, one file hash, one code version.

Oracles: hashlib over whole file bytes; the two 0.1 formulas' values for a
fixed manifest, computed with the 0.1 code (``splits.store_fingerprint``
and ``materialise.catalog_fingerprint`` at 83d45ec) and written down here;
pyproject.toml read with tomllib; the package's source read by AST.
"""
from __future__ import annotations

import ast
import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

import d3dfacs
from d3dfacs.splits import load, make_splits, read_meta
from d3dfacs.store import Store
from d3dfacs.store.fingerprint import (HASH_BLOCK_BYTES, catalogue_fingerprint,
                                       fingerprint_matches, legacy_splits_fingerprint,
                                       sha256_file)

from test_splits import BASIC_AUS, THREE, build_store

ROOT = Path(d3dfacs.__file__).resolve().parents[1]

#: A manifest and what 0.1 recorded for it: ``store_fingerprint`` in a splits
#: folder, ``catalog_fingerprint`` in a materialised subset.
MANIFEST = {"tables": {"sequences": {"sha256": "a" * 64, "rows": 3},
                       "derived": {"sha256": "b" * 64}, "au_codes": {"sha256": "c" * 64}}}
OLD_SPLITS = "32665cbff6f9496511de3d7107c77ddab2ce3745972bfac9ca193663c50bbab1"
OLD_MATERIALISE = "8b46e34c2726c6f9affdddc45af3071444052cb676cfa8accd8f95f4ae75ed7d"


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("three") / "store", THREE, n_frames=5)


@pytest.mark.parametrize("size", [0, 1, HASH_BLOCK_BYTES, 2 * HASH_BLOCK_BYTES + 7])
def test_the_file_hash_is_sha256_of_the_bytes(tmp_path, size):
    import hashlib
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    path = tmp_path / "f.bin"
    path.write_bytes(data)
    assert sha256_file(path) == hashlib.sha256(data).hexdigest()


def test_the_fingerprint_keeps_materialise_records_and_reads_old_splits_records():
    assert catalogue_fingerprint(MANIFEST) == OLD_MATERIALISE  # unchanged formula
    assert legacy_splits_fingerprint(MANIFEST) == OLD_SPLITS
    assert fingerprint_matches(MANIFEST, OLD_SPLITS) and fingerprint_matches(MANIFEST, OLD_MATERIALISE)
    other = {"tables": dict(MANIFEST["tables"], derived={"sha256": "d" * 64})}
    assert not fingerprint_matches(other, OLD_SPLITS)
    assert not fingerprint_matches(other, OLD_MATERIALISE)
    assert not fingerprint_matches(MANIFEST, "") and not fingerprint_matches(MANIFEST, None)


def test_splits_and_materialise_record_one_fingerprint_for_one_store(three, tmp_path):
    from d3dfacs.materialise import materialise
    made = make_splits(three, "loso", aus=BASIC_AUS, out=tmp_path / "splits")
    subset = materialise(three, stage="raw", out=tmp_path / "subset", progress=False)
    assert made.fingerprint == subset.parent["catalog_fingerprint"] == catalogue_fingerprint(three)
    assert read_meta(tmp_path / "splits")["store_fingerprint"] == made.fingerprint
    from d3dfacs.store.subset import LINEAGE_FILE
    lineage = json.loads((tmp_path / "subset" / "catalog" / LINEAGE_FILE).read_text())
    assert lineage["catalog_fingerprint"] == made.fingerprint
    # a copy elsewhere has the same catalogue, so the same fingerprint
    copy = tmp_path / "copy"
    shutil.copytree(three.root, copy)
    assert catalogue_fingerprint(Store.open(copy)) == made.fingerprint


def test_an_old_splits_folder_still_reads_and_matches_its_store(three, tmp_path):
    """A folder as 0.1 wrote it (``store_fingerprint`` by the old formula)."""
    out = tmp_path / "old"
    make_splits(three, "loso", aus=BASIC_AUS, out=out)
    meta = json.loads((out / "splits.json").read_text())
    meta["store_fingerprint"] = legacy_splits_fingerprint(three)
    (out / "splits.json").write_text(json.dumps(meta))
    assert read_meta(out)["store_fingerprint"] != catalogue_fingerprint(three)
    assert fingerprint_matches(three, read_meta(out)["store_fingerprint"])
    assert len(load(out, fold=0)[1]) > 0


def test_the_version_is_the_pyproject_version():
    """Fails in a venv installed before a version bump: reinstall (pip install -e .)."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        declared = tomllib.load(f)["project"]["version"]
    assert d3dfacs.__version__ == declared, "stale install: run pip install -e . again"
    assert declared != "0.1.0"


def _code_version_values():
    """Every ``"code_version": <expr>`` written by the package, as source text."""
    for path in sorted((ROOT / "d3dfacs").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Dict):
                for key, value in zip(node.keys, node.values):
                    copied = isinstance(value, ast.Subscript) and \
                        ast.unparse(value.slice) == "'code_version'"  # a record read back
                    if isinstance(key, ast.Constant) and key.value == "code_version" and not copied:
                        yield path.relative_to(ROOT), ast.unparse(value), tree


def test_every_code_version_written_is_the_package_version():
    found = list(_code_version_values())
    assert len(found) >= 4  # runner rows and prefixes, model provenance, lineage
    for path, value, tree in found:
        assert value == "__version__", f"{path}: code_version = {value}"
        imported = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                    and any(a.name == "__version__" for a in n.names)]
        assert imported and all(n.module is None and n.level >= 1 for n in imported), \
            f"{path}: __version__ must come from the package face"
