"""Warp encoding error and size against the node spacing, on real registration warps.

Reads the full-resolution ``warp`` every Step-2 method and ``register_global``
stored (a store of the previous layout, or steps run with
``--param cache_views=true``) and encodes frames at several node spacings
(:mod:`d3dfacs.registration.warp_codec`). Per step and spacing it prints:

- ``coarse max`` / ``coarse p99.9``: ``|decoded - warp|`` px (the larger of x
  and y) of the coarse nodes alone, over the covered pixels (where the
  stored ``mask`` is set: the only pixels a rendering uses), i.e. what a
  smooth reduced-resolution field can hold;
- ``max px``: the error with the residual, over every pixel (positions
  beyond the codec's margin compared clamped), to hold
  ``error_bound_px()`` = 1/16 px;
- ``residual %``: pixels with a nonzero residual;
- ``KB/frame``: bytes of nodes + residual compressed with blosc-zstd-3 and
  bit shuffle (the transforms' codec when the table in
  ``docs/registration.md`` was measured; they now write zstd-1 unshuffled in 1 MiB blocks,
  which ``bench_views.py``'s "warp_residual codecs" lines measure).

    python benchmarks/bench_warp_codec.py STORE [--factors 3,5,7,9,11,15] [--frames 4]

The chosen ``DEFAULT_FACTOR``: ``schemas/registration.md``; the measured
table (``docs/results/warp_codec``): ``docs/registration.md``.
"""
from __future__ import annotations

import argparse

import numpy as np

from d3dfacs.names import DONE
from d3dfacs.registration import warp_codec as wc
from d3dfacs.store import Store

from _results import add_result_arguments, command_line, result_name, write_result


def _stored_bytes(codes: np.ndarray) -> int:
    from numcodecs import Blosc
    return len(Blosc(cname="zstd", clevel=3, shuffle=Blosc.BITSHUFFLE).encode(
        np.ascontiguousarray(codes)))


def measure(warp: np.ndarray, mask: np.ndarray, factor: int) -> dict:
    nodes, residual = wc.encode_warp(warp, factor)
    coarse = np.abs(wc.decode_warp(nodes, None, warp.shape[:2], factor) - warp).max(axis=-1)
    rows, cols = warp.shape[:2]
    clamped = np.stack([np.clip(warp[..., 0], -wc.MARGIN_PX, cols - 1 + wc.MARGIN_PX),
                        np.clip(warp[..., 1], -wc.MARGIN_PX, rows - 1 + wc.MARGIN_PX)], -1)
    full = np.abs(wc.decode_warp(nodes, residual, warp.shape[:2], factor) - clamped)
    return {"coarse": coarse[mask], "max": float(full.max()),
            "nonzero": float(np.mean(residual != 0)),
            "bytes": _stored_bytes(nodes) + _stored_bytes(residual)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store")
    parser.add_argument("--factors", default="3,5,7,9,11,15")
    parser.add_argument("--frames", type=int, default=4, help="frames per sequence (evenly spaced)")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    store = Store.open(args.store)
    derived = store.table("derived")
    derived = derived[derived["status"] == DONE]
    factors = [int(f) for f in args.factors.split(",")]
    print(f"{'step':<18} {'factor':>6} {'coarse max':>10} {'coarse p99.9':>12} {'max px':>7} "
          f"{'residual %':>10} {'KB/frame':>9}")
    table = []
    for step, rows in derived.groupby("step"):
        prefixes = [p for p in rows["array_path"]
                    if {f"{p}/warp", f"{p}/mask"} <= _arrays(store, p)]
        for factor in factors if prefixes else []:
            found = []
            for prefix in prefixes:
                warps, masks = (store.open_array(f"{prefix}/{n}") for n in ("warp", "mask"))
                for i in np.unique(np.linspace(0, warps.shape[0] - 1, args.frames).round()):
                    found.append(measure(warps[int(i)], masks[int(i)], factor))
            coarse = np.concatenate([f["coarse"] for f in found])
            print(f"{step:<18} {factor:>6} {coarse.max():10.3f} {np.quantile(coarse, 0.999):12.3f} "
                  f"{max(f['max'] for f in found):7.4f} "
                  f"{100 * np.mean([f['nonzero'] for f in found]):10.2f} "
                  f"{np.mean([f['bytes'] for f in found]) / 1e3:9.1f}", flush=True)
            table.append({"step": step, "factor px": factor, "coarse max px": float(coarse.max()),
                          "coarse p99.9 px": float(np.quantile(coarse, 0.999)),
                          "max px (with residual)": max(f["max"] for f in found),
                          "residual %": 100 * float(np.mean([f["nonzero"] for f in found])),
                          "KB/frame": float(np.mean([f["bytes"] for f in found])) / 1e3})
    write_result("warp_codec", table, command=command_line(__file__, argv),
                 results_dir=args.results_dir,
                 meta={"frames per sequence": args.frames,
                       "KB/frame codec": "blosc-zstd-3 bit shuffle"})


def _arrays(store, prefix: str) -> set[str]:
    group = store.zarr_root[prefix]
    return {f"{prefix}/{name}" for name, _ in group.arrays()}


if __name__ == "__main__":
    main()
