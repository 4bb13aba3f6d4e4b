"""Garbage collection of :class:`d3dfacs.store.Store`: old catalogue
versions and array prefixes that nothing refers to."""
from __future__ import annotations

import contextlib
from datetime import datetime

from . import schema as catalogue
from ..errors import StoreError
from .paths import _now

KEEP_VERSIONS = 5


class GcMixin:
    """Garbage collection for :class:`d3dfacs.store.Store`."""

    def gc(self, *, keep: int = KEEP_VERSIONS, grace_seconds: float = 3600.0,
           dry_run: bool = False) -> dict[str, list[str]]:
        """Delete catalogue versions and array prefixes nothing refers to.

        Keeps the current version and the ``keep - 1`` before it (and any
        files they point to), and every array prefix referred to by a kept
        version or by a version younger than ``grace_seconds`` (a reader may
        still be on it) or itself younger than ``grace_seconds`` (an ingest
        may be writing it and not have committed yet).

        Returns
        -------
        dict
            ``{"versions": [...], "prefixes": [...]}`` of what was (or, with
            ``dry_run``, would be) removed.
        """
        self._require_writable()
        removed: dict[str, list[str]] = {"versions": [], "prefixes": []}
        cutoff = _now().timestamp() - grace_seconds
        with self.lock():
            current = self.read_current()
            kept, young = [current], []
            for version in self.version_numbers():
                with contextlib.suppress(FileNotFoundError, StoreError):
                    manifest = self.read_version(version)
                    if current["version"] - keep < version <= current["version"]:
                        kept.append(manifest)
                    elif _created_s(manifest.get("created_at")) > cutoff:
                        young.append(manifest)
            live_dirs = {entry["path"].split("/")[0] for m in kept
                         for entry in m["tables"].values()} | {
                catalogue.version_dir(m["version"]) for m in kept}
            # Prefixes of versions in their grace period are kept even when
            # the version's folder goes: a reader may still be on it.
            referenced: set[str] = set()
            for manifest in kept + young:
                with contextlib.suppress(FileNotFoundError, StoreError):
                    referenced |= self.referenced_prefixes(manifest, cache=False)
            for version in self.version_numbers():
                name = catalogue.version_dir(version)
                if name in live_dirs or (version > current["version"] and self.is_published(version)):
                    continue  # a version once current above CURRENT: rollback evidence for check
                removed["versions"].append(name)
                if not dry_run:
                    self.fs.rm(self.path("catalog", name), recursive=True)
                    self._named_cache.pop(version, None)
            for prefix in self.array_prefixes():
                if any(prefix == r or r.startswith(prefix + "/") for r in referenced):
                    continue
                try:
                    created_s = _created_s(self.zarr_root[prefix].attrs.get("created_at"))
                except KeyError:
                    created_s = 0.0
                if created_s > cutoff:
                    continue
                removed["prefixes"].append(prefix)
                if not dry_run:
                    self.fs.rm(self.path("zarr", prefix), recursive=True)
        return removed

    def array_prefixes(self) -> list[str]:
        """Every ``sequences/<subject>/<folder>/<step>/<key>`` folder, by listing."""
        level = [self.path("zarr", "sequences")]
        for _ in range(4):
            children = []
            for path in level:
                if not self.fs.isdir(path):
                    continue
                children += [p.rstrip("/") for p in self.fs.ls(path, detail=False)
                             if not p.rstrip("/").endswith("zarr.json")]
            level = children
        base = self.path("zarr") + "/"
        return sorted(p[len(base):] if p.startswith(base) else p.split("/zarr/", 1)[-1]
                      for p in level)

    _array_prefixes = array_prefixes

    def nbytes(self) -> int:
        """Bytes on storage under the store (arrays and all catalogue versions)."""
        return int(self.fs.du(self.root, total=True))


def _created_s(created) -> float:
    try:
        return datetime.fromisoformat(created).timestamp() if created else 0.0
    except (ValueError, TypeError):
        return 0.0
