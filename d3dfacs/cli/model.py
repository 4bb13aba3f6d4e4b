"""``d3dfacs model``: inspect a built morphable model, as tables and figures."""
from __future__ import annotations

from pathlib import Path

from ._common import add_store_arguments, open_store, print_table

NAME = "model"
ORDER = 50
HELP = "Show a morphable model: variance explained per component, figures of its modes."
EXAMPLES = """
  d3dfacs model STORE default --info                 # table + variance PNG
  d3dfacs model STORE default --figures out/         # variance and mean / +-3 sigma renders
  d3dfacs model STORE --list                         # the models in the store
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("name", nargs="?", default="default", help="model name (default 'default')")
    parser.add_argument("--info", action="store_true", help="variance explained per component")
    parser.add_argument("--png", default=None, help="with --info: where to write the plot "
                                                    "(default ./<name>_variance.png)")
    parser.add_argument("--figures", default=None, metavar="DIR",
                        help="write variance and mode-render PNGs into DIR")
    parser.add_argument("--list", action="store_true", help="list the models in the store")


def variance_table(model):
    import pandas as pd
    rows = []
    for label, linear in (("shape", model.shape), ("texture", model.texture)):
        if linear is None:
            continue
        for k, (share, cumulative) in enumerate(zip(linear.variance_explained,
                                                    linear.cumulative_variance), start=1):
            rows.append({"model": label, "component": k, "variance": float(linear.eigenvalues[k - 1]),
                         "explained": round(float(share), 5), "cumulative": round(float(cumulative), 5)})
    return pd.DataFrame(rows)


def run(args) -> int:
    from ..model.figures import plot_variance_explained, render_modes
    from ..names import MODEL_PREFIX
    from ..model.api import open_model
    store = open_store(args)
    if args.list:
        steps = sorted(s for s in store.table("derived")["step"].unique() if s.startswith(MODEL_PREFIX))
        print("\n".join(s[len(MODEL_PREFIX):] for s in steps) or "(no models)")
        return 0
    model = open_model(store, args.name)
    print(f"model {model.name}: {model.n_vertices} vertices, {len(model.faces)} faces, "
          f"{model.shape.n_components} shape and "
          f"{0 if model.texture is None else model.texture.n_components} texture components, "
          f"trained on {len(model.trained_on)} frames of "
          f"{model.trained_on['sequence_id'].nunique()} sequences")
    if args.info or not args.figures:
        print_table(variance_table(model))
        png = args.png or f"{model.name}_variance.png"
        print(f"wrote {plot_variance_explained(model, png)}")
    if args.figures:
        out = Path(args.figures)
        out.mkdir(parents=True, exist_ok=True)
        print(f"wrote {plot_variance_explained(model, out / f'{model.name}_variance.png')}")
        print(f"wrote {render_modes(model, out / f'{model.name}_modes.png')}")
    return 0
