"""A step's source may not change without its ``version``: the committed
digests of ``d3dfacs/transforms/versions.json`` against the code."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from d3dfacs.transforms import versions
from d3dfacs.transforms.registry import available

ROOT = Path(versions.__file__).resolve().parent


def test_every_step_matches_its_committed_digest():
    lines = versions.problems(versions.current(), versions.read_table())
    assert not lines, "\n".join(lines)


def test_the_table_names_every_registered_step_and_its_modules():
    table = versions.read_table()
    assert set(table) == set(available())
    # registration steps are covered with their private helpers
    assert "_register" in table["lk"]["modules"]
    assert {"aam_dense", "aam_tps", "_register"} <= set(table["aam_dense"]["modules"])
    assert not set().union(*(set(e["modules"]) for e in table.values())) & versions.FRAMEWORK


def _copy(tmp_path) -> Path:
    root = tmp_path / "transforms"
    shutil.copytree(ROOT, root, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def test_a_code_change_in_a_helper_changes_the_digest_and_is_reported(tmp_path):
    """Fault injection on a copy: one changed constant in ``_register.py``
    changes the digest of every step that imports it, and not of the rest;
    the report asks for a version bump by name."""
    root = _copy(tmp_path)
    before = {m: versions.step_digest(m, root)[1] for m in ("lk", "rasterise")}
    source = (root / "_register.py").read_text()
    tree_line = next(line for line in source.splitlines() if line.startswith("def "))
    (root / "_register.py").write_text(source.replace(tree_line, "_PLANTED = 1\n\n\n" + tree_line, 1))
    assert versions.step_digest("lk", root)[1] != before["lk"]
    assert versions.step_digest("rasterise", root)[1] == before["rasterise"]
    recorded = versions.read_table()
    now = json.loads(json.dumps(recorded))
    now["lk"]["sha256"] = versions.step_digest("lk", root)[1]
    lines = versions.problems(now, recorded)
    assert len(lines) == 1 and lines[0].startswith("step lk changed")
    assert "bump its version" in lines[0] and versions.UPDATE_COMMAND in lines[0]
    now["lk"]["version"] = str(int(recorded["lk"]["version"]) + 1)  # bumped: only stale
    assert "bump" not in versions.problems(now, recorded)[0]


def test_comments_docstrings_and_formatting_do_not_change_the_digest(tmp_path):
    root = _copy(tmp_path)
    before = versions.step_digest("rasterise", root)[1]
    source = (root / "rasterise.py").read_text()
    edited = ('"""A new module docstring."""\n# a new comment\n'
              + source.split('"""', 2)[2].split("\n", 1)[1]).replace("\n\n\n", "\n\n\n\n")
    (root / "rasterise.py").write_text(edited)
    assert versions.step_digest("rasterise", root)[1] == before
    (root / "rasterise.py").write_text(source.replace("np.float32", "np.float64", 1))
    assert versions.step_digest("rasterise", root)[1] != before


def test_update_refuses_a_changed_step_with_its_old_version(tmp_path, monkeypatch):
    """``--update`` is not a way around the bump: a table that records another
    digest for an unchanged version is not rewritten."""
    table = tmp_path / "versions.json"
    recorded = versions.current()
    recorded["rasterise"]["sha256"] = "0" * 64
    table.write_text(json.dumps(recorded))
    reasons = versions.update(table)
    assert reasons and "rasterise" in reasons[0] and "bump" in reasons[0]
    assert json.loads(table.read_text())["rasterise"]["sha256"] == "0" * 64
    assert versions.update(table, force=True) == []
    assert json.loads(table.read_text()) == versions.current()


def test_the_command_line_check_passes_on_the_committed_table():
    done = subprocess.run([sys.executable, "-m", "d3dfacs.transforms.versions"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
