"""The viewer's HTTP server: the page, and the store's data as JSON or raw bytes.

Safety: the server binds ``127.0.0.1`` only and answers only

- the page's own files, by exact name from a fixed list (``STATIC``), read
  from the package, never a path built from the URL;
- ``/api/...`` queries whose sequence, stage, method and model names are
  looked up in the store's current catalogue (anything else is a 404/400),
  read through the Store API;
- requests whose ``Host`` header names the loopback address (a page on
  another site cannot reach it through DNS rebinding).

So no URL reaches a file outside the store, whatever ``..`` or encoding it
holds.
"""
from __future__ import annotations

import json
import logging
import threading
from functools import lru_cache
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlsplit

import numpy as np

from ..errors import D3dfacsError, ParameterError, StoreError

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
#: The page's files: URL path -> (package file, content type).
STATIC = {"/": ("index.html", "text/html; charset=utf-8"),
          "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/gl.js": ("gl.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8")}
CATALOGUE_COLUMNS = ["sequence_id", "subject", "combo", "n_frames", "peak_frame"]
N_MODEL_MODES = 5
#: Stages whose per-frame meshes the page offers: registered, and pose-removed.
MESH_STAGES = ("meshes:", "procrustes:")


class NotFound(D3dfacsError):
    """A name the store's catalogue does not have."""


@lru_cache(maxsize=None)
def _static(name: str) -> bytes:
    return resources.files("d3dfacs.viewer").joinpath("static", name).read_bytes()


def _refuse_links_out(store, sequence) -> None:
    """Never serve through a symbolic link that leads out of the store."""
    from ..store.integrity import links_out
    for stage, prefix in sequence.prefixes.items():
        if links_out(store, prefix):
            raise StoreError(f"{sequence.id}: zarr/{prefix} ({stage}) holds a symbolic link "
                             "out of the store; refused ('d3dfacs check --deep STORE' lists it)")


def public_message(error: Exception, store) -> str:
    """An error's one-line text for a browser: the store's folder shown as
    ``STORE``, any other absolute path as ``<path>``, control characters
    escaped, at most 300 characters (no file system layout, no file bytes)."""
    import os
    import re
    text = str(error)
    for root in sorted({os.path.realpath(store.root), store.root, str(store.url)}, key=len,
                       reverse=True):
        if root and root not in ("/", "."):
            text = text.replace(root, "STORE")
    text = re.sub(r"(?<![\w.:])/(?:[^\s'\"/:,;()]+/?)+", "<path>", text)
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= 300 else text[:297] + "..."


class ViewerData:
    """What the page asks for, answered from one store through its API."""

    def __init__(self, store):
        self.store = store
        self._sequences = {}
        self._lock = threading.Lock()
        self._dense = DenseCache(self)

    def sequence(self, sequence_id: str):
        from ..access.front import Sequence
        ids = set(self.store.table("sequences")["sequence_id"])
        if sequence_id not in ids:
            raise NotFound(f"no sequence {sequence_id!r}")
        with self._lock:
            if sequence_id not in self._sequences:
                sequence = Sequence(self.store, sequence_id)
                _refuse_links_out(self.store, sequence)
                self._sequences[sequence_id] = sequence
            return self._sequences[sequence_id]

    def _array(self, sequence, stage: str, name: str):
        if stage not in sequence.prefixes:
            raise NotFound(f"{sequence.id} has no stage {stage!r}")
        from ..transforms.views import open_output  # a registration's renderings too
        return open_output(self.store, sequence.prefixes[stage], name)

    def _has(self, sequence, stage: str, name: str) -> bool:
        try:
            self._array(sequence, stage, name)
            return True
        except D3dfacsError:
            return False

    # -- answers ----------------------------------------------------------

    def catalogue(self, query: dict) -> dict:
        def one(key):
            value = query.get(key, [""])[0].strip()
            return value or None
        mode = one("mode") or "all"
        if mode not in ("all", "any", "none", "exactly"):
            raise ParameterError(f"mode must be all, any, none or exactly, not {mode!r}")
        filters = {"subject": one("subject")}
        codes = one("aus")
        if codes:
            filters[{"all": "all_of", "any": "any_of", "none": "none_of",
                     "exactly": "exactly"}[mode]] = codes
        frame = self.store.sequences(**filters)[CATALOGUE_COLUMNS]
        return {"columns": CATALOGUE_COLUMNS,
                "rows": json.loads(frame.to_json(orient="values"))}

    def describe(self, sequence_id: str) -> dict:
        sequence = self.sequence(sequence_id)
        texture = self._array(sequence, "raw", "texture")
        stages = sequence.stages
        landmarks = [s for s in stages if self._has(sequence, s, "landmarks")]
        if self._has(sequence, "raw", "groundtruth/landmarks_px"):
            landmarks.append("groundtruth")
        dense = ([s for s in landmarks if s != "groundtruth" and self._has(sequence, s, "warp")]
                 if self._has(sequence, "raw", "groundtruth/canonical_mm") else [])
        meshes = [s for s in stages if s.startswith(MESH_STAGES)]
        return {"id": sequence.id, "combo": sequence.row["combo"],
                "frames": [int(f) for f in sequence.frames()],
                "rows": int(texture.shape[1]), "cols": int(texture.shape[2]),
                "stages": stages, "landmarks": landmarks, "dense": dense, "meshes": meshes}

    def texture(self, sequence_id: str, index: int) -> bytes:
        array = self._array(self.sequence(sequence_id), "raw", "texture")
        return np.ascontiguousarray(array[_frame(index, array.shape[0])]).tobytes()

    def landmarks(self, sequence_id: str, stage: str) -> dict:
        sequence = self.sequence(sequence_id)
        if stage == "groundtruth":
            points = self._array(sequence, "raw", "groundtruth/landmarks_px")[...]
        else:
            points = self._array(sequence, stage, "landmarks")[...]
        return {"stage": stage, "points": np.round(np.asarray(points, np.float64), 2).tolist()}

    def heatmap(self, sequence_id: str, stage: str, index: int) -> tuple[bytes, float]:
        """One frame's dense error (rows, cols) float32 mm, NaN where undefined,
        and its maximum; every frame of the sequence is computed on the first
        request (:class:`DenseCache`)."""
        maps = self._dense.maps(sequence_id, stage)
        error = maps[_frame(index, maps.shape[0])]
        finite = error[np.isfinite(error)]
        return error.tobytes(), float(finite.max()) if finite.size else 0.0

    def mesh(self, sequence_id: str, stage: str, index: int) -> dict:
        sequence = self.sequence(sequence_id)
        vertices = self._array(sequence, stage, "vertices_mm")
        index = _frame(index, vertices.shape[0])
        colours = self._array(sequence, stage, "colours")[index]
        return {"vertices": np.round(vertices[index].astype(np.float64), 3).ravel().tolist(),
                "faces": self._array(sequence, stage, "faces")[...].ravel().tolist(),
                "colours": np.asarray(colours).ravel().tolist()}

    def models(self) -> list[str]:
        derived = self.store.table("derived")
        return sorted(s[len("model_"):] for s in derived["step"].unique()
                      if s.startswith("model_"))

    @lru_cache(maxsize=8)
    def model(self, name: str):
        from ..model.api import open_model
        if name not in self.models():
            raise NotFound(f"no model {name!r}")
        return open_model(self.store, name)

    def model_info(self, name: str) -> dict:
        model = self.model(name)
        k = min(N_MODEL_MODES, model.shape.n_components)
        image = self.model_texture(name)
        return {"name": name, "modes": k, "sigma": model.shape.sigma[:k].tolist(),
                "colours": _mean_colours(model),
                "texture": None if image is None else list(image.shape[:2]),
                "uv": np.round(model.uv_grid, 5).ravel().tolist(),
                "faces": np.asarray(model.faces).ravel().tolist(),
                "has_au_basis": model.au_basis is not None,
                "au_codes": [] if model.au_basis is None else
                [int(c) for c in getattr(model.au_basis, "codes", [])]}

    def model_texture(self, name: str) -> np.ndarray | None:
        """The texture model's mean UV image (rows, cols, 3) uint8, OBJ
        convention (row 0 at t = 1), or None (no UV texture model)."""
        from ..model import model_texture_image
        return model_texture_image(self.model(name))

    def model_mesh(self, name: str, query: dict) -> dict:
        model = self.model(name)
        facs = query.get("facs", [""])[0].strip()
        if facs:
            vertices = model.synthesise(facs)
        else:
            k = min(N_MODEL_MODES, model.shape.n_components)
            b = np.zeros(model.shape.n_components)
            given = [float(v) for v in query.get("b", [""])[0].split(",") if v.strip()]
            if len(given) > k or not all(np.isfinite(given)):
                raise ParameterError(f"b: at most {k} finite values (in standard deviations)")
            b[:len(given)] = np.clip(given, -3, 3) * model.shape.sigma[:len(given)]
            vertices = model.reconstruct(b)
        return {"vertices": np.round(np.asarray(vertices, np.float64), 3).ravel().tolist()}


class DenseCache:
    """Dense error maps of whole sequences, (frames, rows, cols) float32 mm,
    for the last few (sequence, stage) pairs.

    One :func:`~d3dfacs.evaluation.dense.sequence_dense_errors` pass over all
    frames shares the neutral frame's canonical image, where a pass per frame
    remade it every time; concurrent requests for the same pair wait for the
    one computation.
    """

    def __init__(self, data: "ViewerData", size: int = 6):
        self.data, self.size = data, size
        self._maps: dict = {}
        self._locks: dict = {}
        self._lock = threading.Lock()

    def maps(self, sequence_id: str, stage: str) -> np.ndarray:
        key = (sequence_id, stage)
        with self._lock:
            if key in self._maps:
                return self._maps[key]
        if stage not in self.data.describe(sequence_id)["dense"]:  # before a lock is kept for it
            raise NotFound(f"{sequence_id}: no dense error for {stage!r} (needs ground truth)")
        with self._lock:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            with self._lock:
                maps = self._maps.get(key)
            if maps is None:
                maps = self._compute(sequence_id, stage)
                with self._lock:
                    while len(self._maps) >= self.size:
                        self._maps.pop(next(iter(self._maps)))
                    self._maps[key] = maps
            return maps

    def _compute(self, sequence_id: str, stage: str) -> np.ndarray:
        from ..evaluation.dense import sequence_dense_errors
        sequence = self.data.sequence(sequence_id)
        n = len(sequence.frames())
        result = sequence_dense_errors(self.data.store, sequence.row,
                                       {stage: sequence.prefixes[stage]},
                                       keep_frames=range(n), frame_step=1)
        return np.stack([np.asarray(result.maps[(stage, i)], np.float32) for i in range(n)])


def _mean_colours(model) -> list | None:
    """The texture model's mean as per-vertex 8-bit colours, if it has one of that shape."""
    if model.texture is None:
        return None
    colours = np.asarray(model.reconstruct_texture(np.zeros(model.texture.n_components)))
    if colours.shape != (model.n_vertices, 3):
        return None
    return np.clip(np.rint(colours), 0, 255).astype(np.uint8).ravel().tolist()


def _frame(index, n: int) -> int:
    index = int(index)
    if not 0 <= index < n:
        raise ParameterError(f"frame {index} out of range 0..{n - 1}")
    return index


#: The page's scripts are /gl.js and /app.js; nothing inline, no plugins, no framing.
CSP = ("default-src 'self'; script-src 'self'; object-src 'none'; base-uri 'none'; "
       "form-action 'none'; frame-ancestors 'none'")


class _Handler(BaseHTTPRequestHandler):
    data: ViewerData
    server_version = "d3dfacs-view"

    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        log.info("%s " + format, self.address_string(), *args)

    def _send(self, status, body: bytes, content_type: str, headers: dict | None = None):
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        # Defence in depth beside app.js's text-only DOM building (issue 26):
        # only this server's own script files run, never inline handlers.
        self.send_header("Content-Security-Policy", CSP)
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, value, status=HTTPStatus.OK):
        self._send(status, json.dumps(value).encode(), "application/json")

    def do_GET(self):  # noqa: N802 - http.server's name
        host = (self.headers.get("Host") or "").rsplit(":", 1)[0]
        if host not in (HOST, "localhost"):
            return self._json({"error": "this server answers only on loopback"},
                              HTTPStatus.FORBIDDEN)
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        try:
            if url.path in STATIC:
                name, kind = STATIC[url.path]
                return self._send(HTTPStatus.OK, _static(name), kind)
            if url.path.startswith("/api/"):
                return self._api(url.path[len("/api/"):], query)
        except NotFound as error:
            return self._json({"error": public_message(error, self.data.store)},
                              HTTPStatus.NOT_FOUND)
        except (D3dfacsError, ValueError, KeyError) as error:
            return self._json({"error": public_message(error, self.data.store)},
                              HTTPStatus.BAD_REQUEST)
        self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)

    def _api(self, name: str, query: dict):
        def arg(key):
            try:
                return query[key][0]
            except KeyError:
                raise ParameterError(f"missing parameter {key!r}") from None
        data = self.data
        if name == "catalogue":
            return self._json(data.catalogue(query))
        if name == "sequence":
            return self._json(data.describe(arg("id")))
        if name == "texture":
            return self._send(HTTPStatus.OK, data.texture(arg("id"), arg("frame")),
                              "application/octet-stream")
        if name == "landmarks":
            return self._json(data.landmarks(arg("id"), arg("stage")))
        if name == "heatmap":
            body, top = data.heatmap(arg("id"), arg("stage"), arg("frame"))
            return self._send(HTTPStatus.OK, body, "application/octet-stream",
                              {"X-Max-mm": f"{top:.6g}"})
        if name == "mesh":
            return self._json(data.mesh(arg("id"), arg("stage"), arg("frame")))
        if name == "models":
            return self._json(data.models())
        if name == "model":
            return self._json(data.model_info(arg("name")))
        if name == "model_texture":
            image = data.model_texture(arg("name"))
            if image is None:
                raise NotFound(f"model {arg('name')!r} has no UV texture model")
            return self._send(HTTPStatus.OK, np.ascontiguousarray(image).tobytes(),
                              "application/octet-stream",
                              {"X-Rows": str(image.shape[0]), "X-Cols": str(image.shape[1])})
        if name == "model_mesh":
            return self._json(data.model_mesh(arg("name"), query))
        raise NotFound(f"no API {name!r}")


def make_server(store, port: int = 0) -> ThreadingHTTPServer:
    """A viewer server for ``store`` on ``127.0.0.1:port`` (0: a free port);
    call ``serve_forever()`` on it, ``shutdown()`` to stop."""
    handler = type("Handler", (_Handler,), {"data": ViewerData(store)})
    server = ThreadingHTTPServer((HOST, int(port)), handler)
    server.daemon_threads = True
    return server
