"""Store size and read cost of registrations: compact warps + views vs stored renderings.

Generates a few paper-size frames (``d3dfacs synth --preset table2``: 1024x1280
UV maps, ~30K vertices; one subject, 2 sequences, ``--frames`` frames each),
ingests and rasterises them, then runs every Step-2 method and
``register_global`` twice in this process (``executor="serial"``): with the
default layout (``warp_field`` + ``warp_residual``, renderings computed on
read) and with ``cache_views=true`` (also stores ``warp``, ``texture``,
``image3d`` and ``mask``: the previous layout's arrays). Prints per step:

- MB per frame stored (the bytes of the step's prefixes / frames),
- core-seconds per frame of the run (user + system CPU of this process),
- view read ms per frame (best of 3 passes, once a sequence is open: its
  frames 2..n): core-ms to read ``texture``, ``image3d`` and ``mask`` of a
  frame through :func:`d3dfacs.transforms.views.open_output` (computed),
  and the same reads of the stored arrays (cache), with the ratio; then
  each view read alone per frame (``texture``: what the evaluation and the
  texture model read; ``image3d``; ``mask``; ``warp``) and the stored
  ``texture``; and "open ms", what opening a sequence's three views adds
  once per sequence (its arrays opened, a composed output's template warp
  decoded: spread over ~90 frames in the corpus),

and the largest warp difference between the views and the exact warps (px).
Last, the warp decode alone (one paper-size frame, best of 10, ms): the one-pass kernel
against the OpenCV decoding it replaced (``cv2.resize`` per component, then
the identity and residual added); each array a view reads, read by zarr
and by :func:`d3dfacs.store.chunk_read.read_frame` (what the views use);
Step 1's 3D image codes stored as planes with lz4 (the default), interleaved
with lz4, and as planes with bit-shuffled zstd (the previous default): size,
write, read and read + resample per frame; each method's warp residuals with
unshuffled zstd-1 (the default), bit-shuffled zstd-1 (the previous default)
and blosc-lz4; and Step 1's masks with lz4 unshuffled (the default) and
bit-shuffled: size and read per frame.

    nice -n 10 python benchmarks/bench_views.py [--frames 6] [--workdir DIR]
        [--methods lk,lk_tps,aam_tps,aam_flow,aam_dense] [--difficulty paper]

One core is used (OpenCV single-threaded). Reduced size: 12 frames, not a
corpus; per-frame figures do not depend on the frame count.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, as the figures say

import argparse
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from _results import add_result_arguments, command_line, result_name, write_result


def _cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _bytes(root: Path, prefixes) -> int:
    return sum(_folder_bytes(root / "zarr" / p) for p in prefixes)


def _best_ms(read, n: int, passes: int = 3) -> float:
    """Best of ``passes`` passes' core-ms per call of ``read(i)``, ``i < n``."""
    best = np.inf
    for _ in range(passes):
        started = _cpu()
        for i in range(n):
            read(i)
        best = min(best, (_cpu() - started) * 1e3 / n)
    return best


def _rewritten(path: str, values: np.ndarray, compressors) -> tuple[float, float]:
    """``values (frame, ...)`` written to a new one-frame-per-chunk array with
    ``compressors``: its MB per frame, and core-ms to read a frame by
    ``read_frame`` (as the views read), best of 3 passes."""
    import zarr
    from d3dfacs.store.chunk_read import read_frame
    array = zarr.create_array(path, shape=values.shape, dtype=values.dtype,
                              chunks=(1,) + values.shape[1:], compressors=compressors)
    array[...] = values
    return (_folder_bytes(path) / len(values) / 1e6,
            _best_ms(lambda i: read_frame(array, i), len(values)))


def _run(store, step, params):
    from d3dfacs.transforms import run
    started = _cpu()
    report = run(store, step, params=params, executor="serial", progress=False, force=True)
    if report.failed:
        raise SystemExit(f"{step} {params}: {report.failed}")
    return _cpu() - started


def _prefixes(store, step):
    derived = store.table("derived")
    rows = derived[(derived["step"] == step) & (derived["status"] == "done")]
    return list(rows["array_path"])


def _read_ms(store, prefixes, n_frames: int, names=("texture", "image3d", "mask"),
             passes: int = 3) -> tuple[float, float]:
    """Core-ms to read ``names`` of every frame through ``open_output``: per
    frame once a sequence is open (frames 2..n; the best of ``passes``
    passes: this machine's cores are shared, and a neighbour's load only
    ever adds time, the timeit convention), and per sequence the opening
    plus its first frame's extra cost (its arrays opened, a composed
    output's template warp decoded)."""
    from d3dfacs.transforms.views import open_output
    best = (np.inf, np.inf)
    for _ in range(passes):
        store.__dict__.pop("_renderings", None)  # no frame left over from an earlier read
        opening = steady = 0.0
        for prefix in prefixes:
            started = _cpu()
            arrays = [open_output(store, prefix, n) for n in names]
            for array in arrays:
                np.asarray(array[0])
            first = _cpu() - started
            started = _cpu()
            for i in range(1, arrays[0].shape[0]):
                for array in arrays:
                    np.asarray(array[i])
            steady += _cpu() - started
            opening += first
        frames = n_frames - len(prefixes)
        per_frame = steady * 1e3 / frames
        best = (min(best[0], per_frame), min(best[1], opening * 1e3 / len(prefixes) - per_frame))
    return best


def _warp_error(store, prefixes) -> float:
    """Largest |decoded - exact| over every pixel, px (positions beyond the
    codec's margin compared clamped, as the codec documents)."""
    from d3dfacs.registration.warp_codec import MARGIN_PX
    from d3dfacs.transforms.views import WARP_FIELD, Renderings
    worst = 0.0
    for prefix in prefixes:
        views = Renderings(store, prefix, store.open_array(f"{prefix}/{WARP_FIELD}"))
        exact = store.open_array(f"{prefix}/warp")
        for i in range(views.n_frames):
            w = exact[i]
            clamped = np.stack([np.clip(w[..., k], -MARGIN_PX, n - 1 + MARGIN_PX)
                                for k, n in enumerate((w.shape[1], w.shape[0]))], -1)
            worst = max(worst, float(np.abs(views.warp(i) - clamped).max()))
    return worst


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6, help="frames per sequence")
    parser.add_argument("--methods", default="lk,lk_tps,aam_tps,aam_flow,aam_dense")
    parser.add_argument("--difficulty", default="paper")
    parser.add_argument("--workdir", help="keep the corpus and store here (default: a temp dir)")
    parser.add_argument("--quick", action="store_true",
                        help="3 frames per sequence, methods lk and aam_dense")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.methods = 3, "lk,aam_dense"
    import cv2
    cv2.setNumThreads(1)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-views-"))
    corpus, url = work / "corpus", work / "store"
    d3dfacs = [sys.executable, "-m", "d3dfacs"]
    if not corpus.exists():
        subprocess.run(d3dfacs + ["synth", "--preset", "table2", "--n-subjects", "1",
                                  "--frames", str(args.frames), "--difficulty", args.difficulty,
                                  "--quiet", str(corpus)], check=True)
    from d3dfacs.store import Store
    if not url.exists():
        subprocess.run(d3dfacs + ["ingest", "--with-groundtruth", "--quiet", str(corpus),
                                  str(url)], check=True)
    store = Store.open(url, mode="r+")
    n_frames = int(store.table("sequences")["n_frames"].sum())
    shape = store.open_array(store.table("sequences")["array_prefix"].iloc[0] + "/texture").shape
    print(f"{n_frames} frames of {shape[1]}x{shape[2]} in {work}")
    raw = _bytes(url, store.table("sequences")["array_prefix"])
    print(f"raw arrays: {raw / n_frames / 1e6:.2f} MB/frame")
    _run(store, "rasterise", {})
    print(f"rasterise: {_bytes(url, _prefixes(store, 'rasterise')) / n_frames / 1e6:.2f} MB/frame")
    print(f"\n{'step':<18} {'MB/frame':>9} {'cache MB':>9} {'ratio':>6} {'core-s/fr':>9} "
          f"{'cache':>6} {'3 views ms':>10} {'cache ms':>9} {'ratio':>6} {'texture':>8} "
          f"{'image3d':>8} {'mask':>6} {'warp':>6} {'cached tex':>10} {'open ms':>9} "
          f"{'max warp err px':>15}")
    table = []
    steps = [(m, m, {}) for m in args.methods.split(",")]
    steps.append(("register_global", "global_aam_dense", {"method": "aam_dense"}))
    for transform, step, params in steps:
        figures = {}
        for cache in (True, False):  # the cached run last-but-one: its warps are exact
            seconds = _run(store, transform, {**params, "cache_views": cache})
            store.refresh()
            prefixes = _prefixes(store, step)
            three = _read_ms(store, prefixes, n_frames)
            figures[cache] = (_bytes(url, prefixes) / n_frames / 1e6, seconds / n_frames,
                              three, [_read_ms(store, prefixes, n_frames, (name,))[0]
                                      for name in ("texture", "image3d", "mask", "warp")])
            if cache:
                error = _warp_error(store, prefixes)
        (mb, cs, (ms, opening), alone), (cmb, ccs, (cms, _), cached) = figures[False], \
            figures[True]
        print(f"{step:<18} {mb:9.3f} {cmb:9.2f} {cmb / mb:6.1f} {cs:9.3f} {ccs:6.3f} "
              f"{ms:10.1f} {cms:9.1f} {ms / cms:6.2f} {alone[0]:8.1f} {alone[1]:8.1f} "
              f"{alone[2]:6.1f} {alone[3]:6.1f} {cached[0]:10.1f} {opening:9.1f} "
              f"{error:15.4f}", flush=True)
        table.append({"step": step, "MB/frame": mb, "cache MB/frame": cmb, "ratio": cmb / mb,
                      "core-s/frame": cs, "cache core-s/frame": ccs,
                      "texture+image3d+mask ms": ms, "cache ms": cms, "read ratio": ms / cms,
                      "texture ms": alone[0], "image3d ms": alone[1], "mask ms": alone[2],
                      "warp ms": alone[3], "cached texture ms": cached[0],
                      "open ms/sequence": opening, "max warp error px": error})
    sizes = [{"array": "raw arrays", "MB/frame": raw / n_frames / 1e6},
             {"array": "rasterise", "MB/frame": _bytes(url, _prefixes(store, "rasterise"))
              / n_frames / 1e6}]
    results = {"views against stored renderings (core-ms per frame, best of 3)": table,
               "stored sizes": sizes,
               "warp decode, one frame": _decode_ms(store, prefixes),
               "3D image view stages (core-ms per frame)": _view_stages(store, prefixes),
               "chunk reads per frame (core-ms)": _chunk_reads(store, prefixes),
               "Step 1's 3D image codes": _image3d_layouts(store, prefixes),
               "warp_residual codecs": _residual_codecs(store, url, args.methods.split(",")),
               "mask codecs": _mask_codecs(store, prefixes)}
    write_result(result_name("views", args.quick), results, command=command_line(__file__, argv),
                 meta={"frames (all sequences)": n_frames, "UV map": f"{shape[1]}x{shape[2]}",
                       "difficulty": args.difficulty, "methods": args.methods},
                 results_dir=args.results_dir)


def _view_stages(store, prefixes) -> list[dict]:
    """Where a 3D image view's time goes: each stage of a frame's read
    (``views.Renderings``) timed alone over frames 1..n of one sequence,
    core-ms per frame, best of 3 passes, for register_global's output and the
    Step-2 output it chains (its compose line: the two warps chained)."""
    from d3dfacs.registration.warp import MaskedResampler, compose_planes
    from d3dfacs.store.chunk_read import read_frame
    from d3dfacs.transforms.views import renderings
    composed = renderings(store, prefixes[0])
    print("\n3D image view stages (core-ms per frame)")
    rows = []
    for label, views in (("Step 2 (" + composed.frame_warps.prefix.split("/")[-2] + ")",
                          composed.frame_warps), ("register_global", composed)):
        warps = views.frame_warps if views is composed else views
        sources, frames = views._sources(), range(1, views.n_frames)
        n = len(frames)
        stored = [(read_frame(warps.field, f), read_frame(warps.residual, f)) for f in frames]
        planes = [views.planes(f) for f in frames]
        masks = [read_frame(sources["mask"], f) for f in frames]
        resamplers = [MaskedResampler(m, p) for m, p in zip(masks, planes)]
        codes = [read_frame(sources["image3d"].array, f) for f in frames]
        coded = [r.inside(c) for r, c in zip(resamplers, codes)]

        def to_mm(i):  # as the view decodes: FixedPointArray.decode into the covered box
            out = np.zeros(resamplers[i].covered.shape + (3,), np.float32)
            sources["image3d"].decode(coded[i], out=out, box=resamplers[i].box)

        stages = {
            # a Step-2 view decodes the warp, register_global its displacement
            "warp read": lambda i: (read_frame(warps.field, frames[i]),
                                    read_frame(warps.residual, frames[i])),
            "warp decode": lambda i: _decoded(warps, *stored[i], identity=views is warps),
            "mask read": lambda i: read_frame(sources["mask"], frames[i]),
            "coverage weights": lambda i: MaskedResampler(masks[i], planes[i]),
            "codes read": lambda i: read_frame(sources["image3d"].array, frames[i]),
            "codes resampled": lambda i: resamplers[i].inside(codes[i]),
            "decoded to mm": to_mm,
        }
        if views is composed:
            moved = [_decoded(warps, *w, identity=False) for w in stored]
            stages["composition"] = lambda i: compose_planes(moved[i], views.template())
        times = {name: _best_ms(stage, n) for name, stage in stages.items()}
        print(f"  {label:18s} " + "   ".join(f"{k} {v:.1f}" for k, v in times.items()))
        rows.append({"view": label, **times})
    return rows


def _decoded(views, nodes, residual, identity: bool):
    """A frame's warp planes decoded from its stored nodes and residual."""
    from d3dfacs.registration.warp_codec import decode_planes
    return decode_planes(nodes, residual, (views.rows, views.cols), views.factor,
                         views.step_px, identity=identity)


def _chunk_reads(store, prefixes) -> list[dict]:
    """Each array a view reads per frame, read by zarr (``array[i]``) and by
    :func:`d3dfacs.store.chunk_read.read_frame` (what the views use): core-ms
    per frame, best of 3 passes, and whether the two agree."""
    from d3dfacs.store.chunk_read import read_frame
    from d3dfacs.transforms.views import renderings
    views = renderings(store, prefixes[0]).frame_warps
    sources = views._sources()
    arrays = {"texture": sources["texture"], "image3d codes": sources["image3d"].array,
              "mask": sources["mask"], "warp_field": views.field, "warp_residual": views.residual}
    print("\nchunk reads per frame (core-ms): zarr array[i] vs read_frame")
    rows = []
    for name, array in arrays.items():
        n = array.shape[0]
        same = all(np.array_equal(np.asarray(array[i]), read_frame(array, i)) for i in range(n))
        zarr_ms = _best_ms(lambda i: array[i], n)
        ours = _best_ms(lambda i: read_frame(array, i), n)
        print(f"  {name:14s} zarr {zarr_ms:5.2f}  read_frame {ours:5.2f}  ({zarr_ms / ours:.1f}x)"
              f"  {'identical' if same else 'DIFFERENT'}")
        rows.append({"array": name, "zarr ms": zarr_ms, "read_frame ms": ours,
                     "ratio": zarr_ms / ours, "values": "identical" if same else "DIFFERENT"})
    return rows


def _mask_codecs(store, prefixes) -> list[dict]:
    """One sequence's Step-1 masks rewritten with the default codec
    (``mask_array_kwargs``: blosc-lz4 unshuffled) and bit-shuffled (the
    previous default): MB and read core-ms per frame."""
    from zarr.codecs import BloscCodec
    from d3dfacs.geometry.image3d import mask_array_kwargs
    from d3dfacs.transforms.views import renderings
    masks = np.asarray(renderings(store, prefixes[0])._sources()["mask"][...])
    codecs = {"default (lz4)": mask_array_kwargs(masks.shape[1:])["compressors"],
              "lz4-bitshuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle",
                                            typesize=1)]}
    print("\nmask codecs (one sequence's Step-1 masks: MB/frame, read ms/frame)")
    with tempfile.TemporaryDirectory() as tmp:
        cells, rows = [], []
        for k, (name, codec) in enumerate(codecs.items()):
            mb, ms = _rewritten(f"{tmp}/{k}", masks, codec)
            cells.append(f"{name} {mb:.4f} MB {ms:4.2f} ms")
            rows.append({"codec": name, "MB/frame": mb, "read ms/frame": ms})
        print("  " + "   ".join(cells))
    return rows


def _image3d_layouts(store, prefixes) -> list[dict]:
    """Step 1's 3D image codes, one sequence's frames rewritten in three
    encodings (the default ``int16-planar-lz4`` first): MB per frame and the
    best of 3 passes' core-ms per frame to write the codes, to read them, and
    to read and resample them as a 3D image view does."""
    import zarr
    from d3dfacs.geometry.image3d import encoding_candidates
    from d3dfacs.registration.warp import MaskedResampler
    from d3dfacs.store.chunk_read import read_frame
    from d3dfacs.transforms.views import renderings
    views = renderings(store, prefixes[0])
    sources = views._sources()
    codes = np.asarray(sources["image3d"].array[...])
    masks = np.asarray(sources["mask"][...])
    planes = [views.planes(i) for i in range(len(codes))]
    print(f"\nStep 1's 3D image codes ({len(codes)} frames; read = the int16 codes by "
          "read_frame, + resample = as a view)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("int16-planar-lz4", "int16-lz4", "int16-planar-bitshuffle-zstd"):
            kwargs = dict(encoding_candidates(codes.shape, 0.01)[name])
            kwargs.pop("attributes", None)
            array = zarr.create_array(f"{tmp}/{name}", shape=codes.shape, **kwargs)
            write = _best_ms(lambda i: array.__setitem__(i, codes[i]), len(codes))
            size = _folder_bytes(f"{tmp}/{name}") / len(codes) / 1e6
            read = _best_ms(lambda i: read_frame(array, i), len(codes))
            resampled = _best_ms(lambda i: MaskedResampler(masks[i], planes[i])(
                read_frame(array, i)), len(codes))
            print(f"  {name:30s} {size:5.2f} MB/frame  write {write:5.1f} ms  read {read:5.1f} ms  "
                  f"read + resample {resampled:5.1f} ms")
            rows.append({"encoding": name, "MB/frame": size, "write ms/frame": write,
                         "read ms/frame (codes)": read, "read + resample ms/frame": resampled})
    return rows


def _residual_codecs(store, url, steps) -> list[dict]:
    """Each Step-2 method's stored warp residuals rewritten with the default
    codec (``_field_kwargs``: blosc-zstd-1 unshuffled in 1 MiB blocks),
    bit-shuffled (the previous default) and blosc-lz4 + byte shuffle: MB per
    frame and the best of 3 passes' core-ms to read a frame (by
    ``read_frame``, as the views read it)."""
    from zarr.codecs import BloscCodec
    from d3dfacs.transforms._register import _field_kwargs
    from d3dfacs.transforms.views import renderings
    codecs = {"default (zstd1-1MiB)": None,
              "zstd1-bitshuffle-1MiB": [BloscCodec(cname="zstd", clevel=1, typesize=2,
                                                   blocksize=1 << 20, shuffle="bitshuffle")],
              "lz4-shuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle", typesize=2)]}
    print("\nwarp_residual codecs (MB/frame, read ms/frame)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for step in steps:
            residual = np.asarray(renderings(store, _prefixes(store, step)[0]).residual[...])
            cells = []
            for k, (name, codec) in enumerate(codecs.items()):
                codec = codec or _field_kwargs(residual.shape, {})["compressors"]
                mb, ms = _rewritten(f"{tmp}/{step}-{k}", residual, codec)
                cells.append(f"{name} {mb:.3f} MB {ms:4.1f} ms")
                rows.append({"step": step, "codec": name, "MB/frame": mb, "read ms/frame": ms})
            print(f"  {step:10s} " + "   ".join(cells))
    return rows


def _decode_ms(store, prefixes) -> list[dict]:
    """The one-pass decode against the OpenCV one it replaced, one frame."""
    import cv2
    from d3dfacs.registration.warp import identity_planes
    from d3dfacs.registration.warp_codec import decode_planes
    from d3dfacs.transforms.views import renderings
    views = renderings(store, prefixes[0]).frame_warps  # a Step-2 output's compact warp
    nodes, residual = np.asarray(views.field[0]), np.asarray(views.residual[0])
    shape, factor, step = (views.rows, views.cols), views.factor, np.float32(views.step_px)

    def opencv():
        start, planes = (factor - 1) // 2, []
        for k in range(2):
            coarse = nodes[..., k].astype(np.float32) * step
            grown = cv2.resize(coarse, (coarse.shape[1] * factor, coarse.shape[0] * factor),
                               interpolation=cv2.INTER_LINEAR)[start:start + shape[0],
                                                               start:start + shape[1]]
            planes.append(grown + identity_planes(*shape)[k] + residual[k] * step)
        return planes

    kernel = lambda: decode_planes(nodes, residual, shape, factor, views.step_px)  # noqa: E731
    times = {}
    for name, decode in (("kernel", kernel), ("opencv", opencv)):
        decode()
        times[name] = _best_ms(lambda i: decode(), 1, passes=10)
    difference = max(float(np.abs(a - b).max()) for a, b in zip(kernel(), opencv()))
    print(f"\nwarp decode, one {shape[0]}x{shape[1]} frame: one-pass kernel "
          f"{times['kernel']:.1f} ms, OpenCV {times['opencv']:.1f} ms "
          f"({times['opencv'] / times['kernel']:.2f}x); largest difference {difference:.1e} px")
    return [{"one-pass kernel ms": times["kernel"], "OpenCV ms": times["opencv"],
             "ratio": times["opencv"] / times["kernel"], "largest difference px": difference}]


if __name__ == "__main__":
    main()
