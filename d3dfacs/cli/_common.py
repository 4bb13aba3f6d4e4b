"""Arguments and helpers shared by the commands that take a STORE."""
from __future__ import annotations

import os

from ..errors import ParameterError
from ..runtime.log import configure_logging  # noqa: F401 (-v/-vv of every command)


def add_store_arguments(parser) -> None:
    parser.add_argument("store", metavar="STORE",
                        help="store folder or fsspec URL (e.g. s3://bucket/d3dfacs)")
    parser.add_argument("--storage-option", action="append", default=[], metavar="KEY=VALUE",
                        help="fsspec storage option, repeatable (e.g. "
                             "endpoint_url=http://127.0.0.1:9000)")


def add_overwrite_argument(parser, what: str = "--out") -> None:
    """``--overwrite``, spelled and explained the same by every command that
    writes (the rule itself is :func:`d3dfacs.runtime.outdir.check_out`'s)."""
    parser.add_argument("--overwrite", action="store_true",
                        help=f"replace an earlier d3dfacs output at {what}, only once the new "
                             "one is complete (files d3dfacs did not write are never replaced)")


def parse_key_values(items: list[str], what: str) -> dict[str, str]:
    """``["a=1", "b=x"]`` -> ``{"a": "1", "b": "x"}``, with a clear error."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ParameterError(f"{what} {item!r} is not KEY=VALUE")
        out[key.strip()] = value
    return out


def storage_options(args) -> dict | None:
    """The ``--storage-option`` arguments as fsspec ``storage_options``.

    Values are JSON where they parse as JSON (``true``, ``false``, ``null``,
    numbers, ``{...}``), else strings, so ``use_listings_cache=false`` is
    ``False``, not the (true) string ``"false"``. A dotted key sets a nested
    option: ``client_kwargs.region_name=eu-west-1``.
    """
    items = parse_key_values(getattr(args, "storage_option", []), "--storage-option")
    if not items:
        return None
    options: dict = {}
    for key, text in items.items():
        target = options
        *parents, leaf = key.split(".")
        for part in parents:
            node = target.setdefault(part, {})
            if not isinstance(node, dict):
                raise ParameterError(f"--storage-option {key}: {part!r} is already a value")
            target = node
        target[leaf] = _option_value(text)
    return _s3_client_options(options)


def _option_value(text: str):
    import json
    try:
        return json.loads(text)
    except ValueError:
        return text


def _s3_client_options(options: dict) -> dict:
    # s3fs takes the endpoint inside client_kwargs; accept it at top level too.
    endpoint = options.pop("endpoint_url", None)
    if endpoint:
        options.setdefault("client_kwargs", {})["endpoint_url"] = str(endpoint)
    return options


def open_store(args, mode: str = "r"):
    """The store the command names, as a reader (:func:`d3dfacs.open_store`).

    A local path that is a file is refused here in one line: the store
    layer would only say "Not a directory" about a file inside it.
    """
    from ..access import StoreReader
    path = str(args.store)
    if "://" not in path and os.path.isfile(path):
        raise ParameterError(f"STORE {path}: is a file, not a store folder (a store is the "
                             f"folder 'd3dfacs ingest' wrote)")
    return StoreReader.open(args.store, storage_options=storage_options(args), mode=mode)


def print_table(frame, fmt: str = "table") -> None:
    if fmt == "csv":
        print(frame.to_csv(index=False), end="")
    elif fmt == "json":
        print(frame.to_json(orient="records", indent=1))
    else:
        print(frame.to_string(index=False) if len(frame) else "(no rows)")
