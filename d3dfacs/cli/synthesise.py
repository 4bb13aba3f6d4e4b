"""``d3dfacs synthesise``: a face showing an AU combination, from the model."""
from __future__ import annotations

from ._common import add_store_arguments, open_store

NAME = "synthesise"
ORDER = 52
HELP = "Synthesise a face for a FACS combination with the model's AU basis; write a textured OBJ."
EXAMPLES = """
  d3dfacs synthesise STORE default "12+25" --out smile.obj
  d3dfacs synthesise STORE default "26" --intensity 0.5 --out jaw.obj
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("model", help="model name")
    parser.add_argument("facs", help="FACS combination, e.g. 12+25")
    parser.add_argument("--intensity", type=float, default=1.0,
                        help="scale of every AU's learnt displacement (1 = as at the peaks)")
    parser.add_argument("--out", required=True, help="the .obj to write (MTL and PNG beside it)")


def run(args) -> int:
    from ..model import export_textured_obj
    from ..transforms.build_model import open_model
    model = open_model(open_store(args), args.model)
    mesh = model.synthesise(args.facs, intensity=args.intensity)
    paths = export_textured_obj(mesh, model.faces, model.uv_grid, args.out)
    print("wrote " + ", ".join(paths.values()))
    return 0
