"""``d3dfacs view``: a local web page for looking at a store's data.

The page (plain JavaScript and WebGL in ``static/``, no external assets)
shows the catalogue with the AU query, a sequence player (texture frames at
60 FPS, landmarks per method, the dense-error heat maps where ground truth
exists), the registered or pose-removed (``procrustes:``) mesh of the current
frame in 3D, and the model explorer (``default`` first, with its texture
model's mean UV image; shape-mode sliders, AU combinations). :mod:`.server`
serves it on 127.0.0.1 from the store's data only.

Comparing methods:

- Landmarks: ground truth is drawn first, as 3 px squares; each method after
  it as 5 px squares, so none hides another's.
- Dense error: every checked method's map on one fixed scale ``S`` mm (5 by
  default; the "scale" box changes it), with a legend. The colour of an error
  ``e`` mm is, with ``t = clamp(e / S, 0, 1)``,
  ``rgb = 255 * (min(1, 2t), 1 - |2t - 1|, max(0, 1 - 2t))`` (blue at 0 mm,
  green at ``S / 2``, red at ``S`` and above), rounded to 8 bits; grey
  ``(40, 40, 40)`` where the error is undefined.
- Playback and scrubbing: when a sequence opens, every frame's texture, heat
  maps and mesh are fetched once and kept, so moving between frames makes
  no request.
"""
from __future__ import annotations

from .server import HOST, make_server


def serve(store, port: int = 8765, *, on_ready=None) -> None:
    """Serve ``store`` on ``http://127.0.0.1:port/`` until interrupted.

    ``on_ready(url)`` is called once the socket listens.
    """
    server = make_server(store, port)
    url = f"http://{HOST}:{server.server_address[1]}/"
    if on_ready is not None:
        on_ready(url)
    try:
        server.serve_forever()
    finally:
        server.server_close()


__all__ = ["HOST", "make_server", "serve"]
