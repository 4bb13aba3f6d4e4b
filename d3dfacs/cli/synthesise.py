"""``d3dfacs synthesise``: a face showing an AU combination, from the model."""
from __future__ import annotations

from ._common import add_overwrite_argument, add_store_arguments, open_store

NAME = "synthesise"
ORDER = 52
HELP = ("Synthesise a face for a FACS combination with the model's AU basis (shape and "
        "texture: wrinkles, lip colour); write OBJ + MTL + PNG (the synthesised UV texture, "
        "or a checkerboard).")
EXAMPLES = """
  d3dfacs synthesise STORE default "12+25" --out smile.obj
  d3dfacs synthesise STORE default "26" --intensity 0.5 --out jaw.obj
  d3dfacs synthesise STORE default "1+2" --texture checkerboard --out brows.obj
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("model", help="model name")
    parser.add_argument("facs", help="FACS combination, e.g. 12+25")
    parser.add_argument("--intensity", type=float, default=1.0,
                        help="scale of every AU's learnt displacement (1 = as at the peaks)")
    parser.add_argument("--out", required=True,
                        help="the .obj to write (MTL and PNG beside it, same name; its folder "
                             "must exist; all three or none are written)")
    add_overwrite_argument(parser, "--out (the .obj, .mtl and .png)")
    parser.add_argument("--texture", choices=("model", "checkerboard"), default="model",
                        help="the PNG: the UV texture synthesised from the AUs (default; a "
                             "model without a texture model falls back to the checkerboard; per-vertex "
                             "colours are baked into a UV image) "
                             "or a checkerboard showing the surface's stretch")


def run(args) -> int:
    from ..model.api import synthesise_obj
    paths, textured = synthesise_obj(open_store(args), args.model, args.facs, args.out,
                                     intensity=args.intensity, texture=args.texture,
                                     overwrite=args.overwrite)
    print("wrote " + ", ".join(paths.values())
          + ("" if textured else " (the model has no texture model: checkerboard)"))
    return 0
