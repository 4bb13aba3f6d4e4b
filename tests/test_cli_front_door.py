"""Front-door mistakes answered in one line with a non-zero exit, never an
empty answer that looks like a real one: an unknown step for ``status``, a
file given as a store, a miscased subject for ``query``."""
from __future__ import annotations

import pytest

from d3dfacs.cli import main

from test_query import build


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build(tmp_path_factory.mktemp("front_door"))


def one_line_error(capsys, argv, code=1) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_status_refuses_an_unknown_step(store, capsys):
    err = one_line_error(capsys, ["status", str(store.url), "--step", "nosuch"])
    assert "step 'nosuch'" in err and "rasterise" in err
    assert main(["status", str(store.url), "--step", "rasterise", "--format", "csv"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("step,") and len(out) == 1 + 7  # every sequence, missing


def test_a_file_is_not_a_store(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("# not a store\n")
    for command in ("info", "query", "status"):
        err = one_line_error(capsys, [command, str(readme)])
        assert "is a file, not a store folder" in err


def test_query_refuses_an_unknown_subject(store, capsys):
    err = one_line_error(capsys, ["query", str(store.url), "--subject", "joe"])
    assert "subject 'joe'" in err and "'Joe'" in err
