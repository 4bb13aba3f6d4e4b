"""Reading the parent's arrays safely: list a prefix's files, walk its
arrays, decode every chunk, and name the array when a read fails.

Both writers read through here, so a damaged source chunk fails the copy
(as a one-line StoreError naming the prefix) instead of being passed on.
"""
from __future__ import annotations

from typing import Any, Iterator

import numpy as np

from ..errors import D3dfacsError, StoreError


def zarr_path(store, prefix: str) -> str:
    return f"{store.root}/zarr/{prefix.strip('/')}"


def list_files(store, prefix: str) -> dict[str, int]:
    """Files under an array prefix (relative path -> bytes), by listing."""
    base = zarr_path(store, prefix)
    if not store.fs.isdir(base):
        raise StoreError(f"{store.url}: the catalogue refers to {prefix!r} but zarr/{prefix} "
                         "does not exist")
    found = store.fs.find(base, detail=True)
    out = {}
    for path, info in found.items():
        path = path.rstrip("/")
        relative = path[len(base.rstrip("/")):].lstrip("/") if path.startswith(base.rstrip("/")) \
            else path.split(f"/zarr/{prefix.strip('/')}/", 1)[-1]
        out[relative] = int(info.get("size") or 0)
    return out


def walk_arrays(group, base: str = "") -> Iterator[tuple[str, Any]]:
    """``(relative name, zarr.Array)`` of every array under a group, sorted."""
    import zarr
    for name, node in sorted(group.members(), key=lambda kv: kv[0]):
        path = f"{base}/{name}" if base else name
        if isinstance(node, zarr.Array):
            yield path, node
        else:
            yield from walk_arrays(node, path)


def _blocks(array) -> Iterator[tuple[slice, ...]]:
    """Regions of one stored chunk (or shard) each, in C order."""
    block = array.shards or array.chunks
    grid = [range(0, s, b) for s, b in zip(array.shape, block)]
    for starts in np.ndindex(*[len(g) for g in grid]):
        yield tuple(slice(g[i], min(g[i] + b, s))
                    for g, i, b, s in zip(grid, starts, block, array.shape))


def decode_all(array, label: str) -> None:
    """Read every chunk of ``array`` once (catches damaged chunks)."""
    if array.size == 0:
        return
    for region in _blocks(array):
        try:
            array[region]
        except Exception as error:  # a codec error of any kind: name the chunk
            raise StoreError(f"{label}: chunk at {[s.start for s in region]} cannot be "
                             f"decoded ({type(error).__name__}: {error})") from None


def _open_group(zarr_store, prefix: str, label: str):
    import zarr
    try:
        return zarr.open_group(zarr_store, path=prefix, mode="r")
    except Exception as error:
        raise StoreError(f"{label}: cannot open the array group ({type(error).__name__}: "
                         f"{error})") from None


def verified_arrays(zarr_store, prefix: str, label: str) -> list[tuple[str, Any]]:
    group = _open_group(zarr_store, prefix, label)
    try:
        return list(walk_arrays(group))
    except Exception as error:
        raise StoreError(f"{label}: damaged array metadata ({type(error).__name__}: "
                         f"{error})") from None


def guarded(frames: Iterator, label: str) -> Iterator:
    """Re-raise a failed read (a damaged chunk) as a StoreError naming the prefix."""
    while True:
        try:
            value = next(frames)
        except StopIteration:
            return
        except D3dfacsError:
            raise
        except Exception as error:
            raise StoreError(f"{label}: cannot be read ({type(error).__name__}: "
                             f"{error})") from None
        yield value


__all__ = ["decode_all", "guarded", "list_files", "verified_arrays", "walk_arrays", "zarr_path"]
