"""Every ```bash and ```python block of README.md runs as it is after the demo.

The README's convention (an HTML comment beside its Quickstart): ```bash and
```python blocks run verbatim after ``d3dfacs demo``, from the folder the
demo was run in; ```text blocks are not run. The blocks are found here by a
parser of their own (fence lines only), not by anything in the package, and
run one process per block (``bash -euo pipefail``, the current interpreter),
in README order: a later block may read what an earlier one wrote.

The demo here is the ``small`` preset's sequences (so every subject,
sequence id and AU the snippets name exists, and ``kfold:3`` splits are made)
at the ``tiny`` preset's size, to keep the test to minutes; that the blocks
also run after the default ``d3dfacs demo`` was checked by hand.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import d3dfacs

README = Path(__file__).resolve().parents[1] / "README.md"
#: Fence languages the README may use, and the ones that are run.
KNOWN_LANGUAGES = {"bash", "python", "text"}
RUN_LANGUAGES = {"bash", "python"}


def fenced_blocks(text: str) -> list[tuple[str, int, str]]:
    """``(language, line number of the opening fence, code)`` per fenced block.

    A fence is a line starting with three backticks; an opening fence's
    language is what follows them (empty if nothing).
    """
    blocks, language, start, lines = [], None, 0, []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.startswith("```"):
            if language is not None:
                lines.append(line)
            continue
        if language is None:
            language, start, lines = line[3:].strip(), number, []
        else:
            blocks.append((language, start, "\n".join(lines) + "\n"))
            language = None
    assert language is None, f"README.md:{start}: a code fence is never closed"
    return blocks


def test_fence_parser_reads_languages_lines_and_code():
    text = "intro\n```bash\necho a\n```\n\n```text\nnot run\n```\n```python\nx = 1\ny = 2\n```\n"
    assert fenced_blocks(text) == [("bash", 2, "echo a\n"), ("text", 6, "not run\n"),
                                   ("python", 9, "x = 1\ny = 2\n")]


def test_every_readme_block_is_labelled_runnable_or_not():
    blocks = fenced_blocks(README.read_text(encoding="utf-8"))
    unlabelled = [f"README.md:{line}: ```{language}" for language, line, _ in blocks
                  if language not in KNOWN_LANGUAGES]
    assert not unlabelled, unlabelled
    assert sum(language in RUN_LANGUAGES for language, _, _ in blocks) >= 5


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    # `d3dfacs` and `python` from this interpreter's environment, and the
    # d3dfacs this test imported (a worktree on PYTHONPATH, or the install).
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    source_root = str(Path(d3dfacs.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [source_root, env.get("PYTHONPATH")]))
    env["MPLBACKEND"] = "Agg"
    return env


def _run_block(language: str, code: str, cwd: Path, env) -> subprocess.CompletedProcess:
    command = (["bash", "-euo", "pipefail", "-c", code] if language == "bash"
               else [sys.executable, "-c", code])
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    """A folder holding ``d3dfacs-demo/`` as ``d3dfacs demo`` writes it."""
    from d3dfacs.demo import run_demo
    from d3dfacs.synth import PRESETS
    root = tmp_path_factory.mktemp("readme")
    tiny = PRESETS["tiny"]
    run_demo(root / "d3dfacs-demo", preset="small", progress=False, n_frames=10,
             resolution=tiny.resolution, n_vertices=tiny.n_vertices)
    return root


@pytest.mark.slow
def test_every_readme_snippet_runs_after_the_demo_and_the_shell_ones_again(demo_dir):
    blocks = [(language, line, code)
              for language, line, code in fenced_blocks(README.read_text(encoding="utf-8"))
              if language in RUN_LANGUAGES]
    env = _environment()
    failures = []
    # The shell blocks (the ones writing folders) twice: a rerun must not
    # clash with what the first run wrote.
    rerun = [block for block in blocks if block[0] == "bash"]
    for attempt, run in (("first run", blocks), ("rerun", rerun)):
        for language, line, code in run:
            done = _run_block(language, code, demo_dir, env)
            if done.returncode != 0:
                first = code.strip().splitlines()[0]
                tail = "\n".join((done.stderr or done.stdout).strip().splitlines()[-5:])
                failures.append(f"{attempt}, README.md:{line} ```{language} `{first}` "
                                f"exited {done.returncode}:\n{tail}")
    assert not failures, "\n\n".join(failures)
