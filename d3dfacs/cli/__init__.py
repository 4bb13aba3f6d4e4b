"""The ``d3dfacs`` command line.

Each subcommand is one module in this package that defines ``NAME``,
``HELP``, ``EXAMPLES`` (shown under ``--help``), ``ORDER`` (its place in the
listing), ``configure(parser)`` and ``run(args) -> int``. Modules are found
by name, so adding a command means adding a file.

Every command also takes ``--quiet`` (no progress bars; ``--no-progress`` is
the same) and ``-v/--verbose`` (``logging`` at INFO, ``-vv`` DEBUG), and
options may come before, between or after positionals
(``parse_intermixed_args``).
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from ..errors import D3dfacsError


def _command_modules():
    modules = []
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(module, "NAME"):
            modules.append(module)
    return sorted(modules, key=lambda m: (getattr(m, "ORDER", 100), m.NAME))


def add_common_options(parser) -> None:
    """``--quiet`` (alias ``--no-progress``) and ``-v/--verbose``, unless the
    command defines them itself."""
    known = parser._option_string_actions
    if "--quiet" not in known:
        parser.add_argument("--quiet", action="store_true", help="no progress bars")
    if "--no-progress" not in known:
        parser.add_argument("--no-progress", dest="quiet", action="store_true",
                            help=argparse.SUPPRESS)
    if "--verbose" not in known:
        parser.add_argument("-v", "--verbose", action="count", default=0,
                            help="log what happens (-v INFO, -vv DEBUG)")


def _configure_logging(verbose: int) -> None:
    from ._common import configure_logging
    configure_logging(verbose)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="d3dfacs",
        description="Dynamic 3D FACS data: synthesise, ingest, query, register "
                    "and model D3DFACS-format corpora.",
        epilog="Run 'd3dfacs COMMAND --help' for a command's options and examples.\n"
               "Start with:  d3dfacs demo",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"d3dfacs {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="log what happens (-v INFO, -vv DEBUG)")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser._d3dfacs_commands = {}
    for module in _command_modules():
        sub = commands.add_parser(
            module.NAME, help=module.HELP, description=module.HELP,
            epilog="examples:\n" + module.EXAMPLES.rstrip(),
            formatter_class=argparse.RawDescriptionHelpFormatter)
        module.configure(sub)
        add_common_options(sub)
        sub.set_defaults(_run=module.run, command=module.NAME)
        parser._d3dfacs_commands[module.NAME] = sub
    return parser


def parse(parser, argv: list[str]) -> argparse.Namespace:
    """Parse ``argv``; a command's options may sit anywhere among its positionals."""
    commands = parser._d3dfacs_commands
    at = next((i for i, a in enumerate(argv) if a in commands), None)
    if at is None:
        return parser.parse_args(argv)
    top = parser.parse_args(argv[:at])
    sub = commands[argv[at]]
    try:
        args = sub.parse_intermixed_args(argv[at + 1:])
    except TypeError:  # argparse cannot intermix this command's positionals
        args = sub.parse_args(argv[at + 1:])
    args.verbose = max(top.verbose, args.verbose)
    return args


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parse(parser, list(sys.argv[1:] if argv is None else argv))
    _configure_logging(getattr(args, "verbose", 0))
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except D3dfacsError as error:
        print(f"d3dfacs {args.command}: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our output went away (| head): not an error of ours.
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as error:  # noqa: BLE001 - environment errors get one line too
        message = environment_error(error)
        if message is None:
            raise
        print(f"d3dfacs {args.command}: error: {message}", file=sys.stderr)
        return 4


def environment_error(error: BaseException) -> str | None:
    """One line for an error of the environment (disk, network, credentials),
    or None for anything else (a bug: let its traceback show).

    Exit status 4 marks these in every command.
    """
    import errno
    module = type(error).__module__.split(".")[0]
    if module in ("botocore", "aiobotocore", "aiohttp", "s3fs"):
        return f"object storage: {type(error).__name__}: {error} (check the endpoint, " \
               "the credentials and the bucket)"
    if isinstance(error, OSError):
        where = f" ({error.filename})" if error.filename else ""
        if error.errno == errno.ENOSPC:
            return f"no space left on the device{where}; nothing half-written was published"
        return f"{error.strerror or error}{where}"
    return None


if __name__ == "__main__":
    sys.exit(main())
