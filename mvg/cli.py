"""The ``mvg`` command line.

Everything is built inside :func:`main`; importing this module does nothing. Each
subcommand lives in :mod:`mvg.commands` as a module with ``add_arguments(parser)`` and
``run(args) -> int``, imported when the parser is built; an optional dependency (pycolmap)
is imported only by the functions that need it. Bad input ends in one line on stderr and exit
status 2; a failure to write an output (a full disk, a read-only file system, ...) in one line
naming the path and the cause, and exit status 3 (:data:`mvg.errors.EXIT_IO`).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import platform
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version

import mvg
from mvg import _core
from mvg.errors import EXIT_IO, MvgError, WriteError, write_error

# name -> (module under mvg.commands, one-line help). A static table, not discovery.
_SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run a guided network on a generated scene (or --scene DIR), fuse, save pictures"),
    "synth": ("synth", "generate procedural synthetic scenes with exact depth (MVSNet layout)"),
    "train": ("train", "train a (guided) MVS network"),
    "eval": ("eval", "evaluate depth maps of a checkpoint on a dataset"),
    "reconstruct": ("reconstruct", "depth for every view of a scene, fused into a coloured point cloud"),
    "fallback": ("fallback", "combine a guided and an unguided checkpoint: unguided where a sample has no hints"),
    "blend": ("blend", "wrap a trained network with a blend head over its hints' dense prior (then train the head)"),
    "sfm": ("sfm", "turn photos (or a COLMAP model) into an mvg scene with SfM-point hints"),
    "import-weights": ("import_weights", "convert an upstream network's published checkpoint into an mvg checkpoint"),
}

log = logging.getLogger("mvg")


def _user_errors() -> tuple[type[BaseException], ...]:
    return (MvgError, ValueError, TypeError, FileNotFoundError, NotADirectoryError, PermissionError)


def _io_error(exc: BaseException) -> BaseException | None:
    """``exc`` as a :class:`mvg.errors.WriteError` when it is a failure to write (mvg's own, or an
    OSError of the file system that a third-party writer raised: a full disk, a read-only file
    system, ...), else None."""
    if isinstance(exc, WriteError):
        return exc
    file_system = (errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EFBIG)  # errors of writes only
    if isinstance(exc, OSError) and exc.errno in file_system:
        return write_error(exc.filename or "output", exc)
    return None


def _one_line(exc: BaseException) -> str:
    """The error's message on one line.

    An error raised in a DataLoader worker is re-raised by torch with the worker's traceback in
    its message; its last line is the original ``Type: message``.
    """
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].startswith("Caught "):
        last = lines[-1]
        return last.split(": ", 1)[1] if ": " in last else last
    return " ".join(line.strip() for line in lines) or type(exc).__name__


def version_line() -> str:
    """``mvg X (core Y; python, numpy, torch versions)``: what a bug report needs, read from the
    installed packages' metadata (torch is not imported)."""
    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return (
        f"mvg {mvg.__version__} (core {_core.__version__}; python {platform.python_version()}, "
        f"numpy {installed('numpy')}, torch {installed('torch')})"
    )


class _Version(argparse.Action):
    """``--version``: computed when asked, so that building the parser stays cheap."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print the versions of mvg and its core, and exit")

    def __call__(self, parser: argparse.ArgumentParser, namespace: object, values: object, option: object = None) -> None:
        print(version_line())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every subcommand's arguments."""
    parser = argparse.ArgumentParser(prog="mvg", description="Guided multi-view stereo.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of errors")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in _SUBCOMMANDS.items():
        module = importlib.import_module(f"mvg.commands.{module_name}")
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(sub_parser)
        sub_parser.set_defaults(_run=module.run)
    return parser


def _configure_logging(verbosity: int) -> None:
    level = logging.WARNING if verbosity < 0 else (logging.INFO if verbosity == 0 else logging.DEBUG)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname).1s %(name)s: %(message)s"))
    root = logging.getLogger("mvg")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``mvg`` command line with ``argv`` (default: ``sys.argv[1:]``); return the exit code."""
    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
    _configure_logging(args.verbose)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        log.error("interrupted")
        return 130
    except Exception as exc:
        io_error = _io_error(exc)
        if args.debug or (io_error is None and not isinstance(exc, _user_errors())):
            raise
        print(f"mvg {args.command}: error: {_one_line(io_error or exc)}", file=sys.stderr)
        return EXIT_IO if io_error is not None else 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
