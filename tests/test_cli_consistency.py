"""The command line: one --quiet everywhere, options anywhere, run --list,
lineage by step name, AU12, logging, and ingest of nothing is an error."""
from __future__ import annotations

import io
import logging
from contextlib import redirect_stderr, redirect_stdout

import pytest

from d3dfacs.cli import build_parser, main
from d3dfacs.names import DEFAULT_METHOD, meshes_step, stage_name


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as stop:
            code = stop.code
    return code, out.getvalue(), err.getvalue()


def test_every_command_takes_quiet_its_alias_and_verbose():
    parser = build_parser()
    for name, sub in parser._d3dfacs_commands.items():
        for option in ("--quiet", "--no-progress", "-v", "--verbose"):
            assert option in sub._option_string_actions, (name, option)
        assert sub._option_string_actions["--quiet"].dest == \
            sub._option_string_actions["--no-progress"].dest == "quiet", name


def test_run_list_works_without_a_store():
    code, out, _ = run_cli("run", "--list")
    assert code == 0
    from d3dfacs.transforms import available
    for step in available():
        assert f"{step} (v" in out


def test_options_anywhere_and_au_prefix(pipeline_store):
    url = pipeline_store.url
    expected = run_cli("query", url, "12", "--subject", "Joe", "--format", "csv")
    assert expected[0] == 0 and "Joe/12+10" in expected[1] and "Gwenda" not in expected[1]
    for argv in (["query", url, "--subject", "Joe", "12", "--format", "csv"],
                 ["query", "--format", "csv", url, "--subject", "Joe", "AU12"],
                 ["-v", "query", url, "--format", "csv", "--subject", "Joe", "12", "--quiet"]):
        assert run_cli(*argv)[:2] == expected[:2], argv


def test_lineage_takes_the_step_names_run_and_status_use(pipeline_store):
    url = pipeline_store.url
    step = meshes_step(DEFAULT_METHOD)
    by_catalogue = run_cli("lineage", url, "Joe/12+10", step)
    assert by_catalogue[0] == 0 and step in by_catalogue[1]
    assert run_cli("lineage", url, "Joe/12+10", stage_name(step))[:2] == by_catalogue[:2]
    code, out, _ = run_cli("lineage", url, "Joe/12+10", "build_model")
    assert code == 0 and out.startswith("model_default")
    code, _, err = run_cli("lineage", url, "Joe/12+10", "sample_meshes")
    assert code == 1 and ", ".join(sorted([step, meshes_step("lk")])) in err
    code, _, err = run_cli("lineage", url, "Joe/12+10", "nonsense")
    assert code == 1 and "has no 'nonsense' output" in err


@pytest.mark.parametrize("make", ["missing", "empty", "file"])
def test_ingest_of_nothing_is_an_error_and_creates_nothing(tmp_path, make):
    raw = tmp_path / "raw"
    if make == "empty":
        raw.mkdir()
    elif make == "file":
        raw.write_text("not a corpus")
    code, _, err = run_cli("ingest", raw, tmp_path / "store", "--quiet")
    assert code == 1 and str(raw) in err and err.count("\n") == 1
    assert not (tmp_path / "store").exists()


@pytest.mark.slow
def test_verbose_logs_the_commits(tiny_corpus, tmp_path):
    root = logging.getLogger()
    handlers = list(root.handlers)
    try:
        with pytest.MonkeyPatch.context() as patch:
            records = []

            class Keep(logging.Handler):
                def emit(self, record):
                    records.append(record)
            patch.setattr(logging, "basicConfig", lambda **kw: root.addHandler(Keep()))
            code, _, _ = run_cli("ingest", tiny_corpus, tmp_path / "store", "--workers", "1",
                                 "--quiet", "-v")
        assert code == 0
        assert any("catalogue v" in r.getMessage() for r in records)
    finally:
        root.handlers[:] = handlers
        logging.getLogger("d3dfacs").setLevel(logging.NOTSET)
