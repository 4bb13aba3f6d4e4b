"""Cold start (issue 15): commands import only what they use, and
``d3dfacs compile`` leaves the first job nothing to compile.

Each check runs in a fresh interpreter (``sys.modules`` of this one holds
whatever earlier tests imported) with its own empty kernel cache.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from d3dfacs.transforms import available, get_transform
from d3dfacs.transforms.registry import _registry


def _python(code: str, cache) -> str:
    environ = {**os.environ, "D3DFACS_NUMBA_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, "-c", code], env=environ, check=True,
                          capture_output=True, text=True).stdout


def _imported(code: str, cache, modules: list[str]) -> dict[str, bool]:
    probe = (f"{code}\nimport json, sys\n"
             f"print(json.dumps({{m: m in sys.modules for m in {modules!r}}}))")
    return json.loads(_python(probe, cache).splitlines()[-1])


def test_raw_format_writers_and_helpers_do_not_import_numba(tmp_path):
    code = ("import d3dfacs.io.obj, d3dfacs.io.bmp, d3dfacs.io.ply, d3dfacs.io.landmarks\n"
            "from d3dfacs.io.obj import write_obj, ObjMesh")
    assert _imported(code, tmp_path, ["numba", "d3dfacs.io._obj_kernels"]) == {
        "numba": False, "d3dfacs.io._obj_kernels": False}


@pytest.mark.slow
def test_read_obj_still_loads_its_kernels(tmp_path):
    code = ("from d3dfacs.io.obj import read_obj\n"
            "mesh = read_obj(b'v 0 0 0\\nv 1 0 0\\nv 0 1 0\\nf 1 2 3\\n')\n"
            "assert mesh.faces_v.tolist() == [[0, 1, 2]]")
    assert _imported(code, tmp_path, ["d3dfacs.io._obj_kernels"]) == {
        "d3dfacs.io._obj_kernels": True}


@pytest.mark.slow
def test_synth_does_not_import_the_obj_reader_or_the_store(tmp_path):
    code = ("from d3dfacs.cli import main\n"
            f"assert main(['synth', {str(tmp_path / 'raw')!r}, '--n-subjects', '1', "
            "'--max-sequences', '1', '--frames', '3', '--quiet']) == 0")
    modules = ["d3dfacs.io._obj_kernels", "zarr", "d3dfacs.store"]
    assert _imported(code, tmp_path / "kernels", modules) == {m: False for m in modules}


@pytest.mark.slow
def test_rasterise_step_does_not_import_the_registration_steps(tmp_path):
    code = "from d3dfacs.transforms import get_transform\nget_transform('rasterise')"
    modules = ["d3dfacs.registration", "d3dfacs.transforms.views", "d3dfacs.transforms.aam_tps",
               "scipy.optimize"]
    assert _imported(code, tmp_path, modules) == {m: False for m in modules}


def test_get_transform_finds_what_the_registry_finds():
    # The registry imports every step's module; get_transform imports one.
    for name in available():
        assert get_transform(name) is _registry()[name]


def _cli(cache, *argv, **env) -> str:
    code = "import sys; from d3dfacs.cli import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, *argv, "--quiet"], check=True,
                          capture_output=True, text=True,
                          env={**os.environ, "D3DFACS_NUMBA_CACHE_DIR": str(cache), **env})
    return done.stdout + done.stderr


@pytest.mark.slow
def test_compile_leaves_the_first_tiny_job_nothing_to_compile(tmp_path):
    cache, raw, store = tmp_path / "kernels", tmp_path / "raw", tmp_path / "store"
    _cli(cache, "compile")
    assert list(cache.rglob("*.nbi")), "compile cached no kernel"
    output = "".join(_cli(cache, *argv, NUMBA_DEBUG_CACHE="1") for argv in (
        ["synth", str(raw), "--preset", "tiny"], ["ingest", str(raw), str(store)],
        ["run", str(store), "rasterise"]))
    assert "data loaded" in output  # numba's own report: the kernels came from the cache
    assert "data saved" not in output  # and none had to be compiled
