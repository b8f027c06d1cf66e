"""The ``trajmem`` command: one module per group of commands. Errors go to stderr with exit
code 2 (one line; ``TRAJMEM_DEBUG=1`` shows the traceback); ``--json`` prints results as JSON."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .. import __version__
from ..errors import ConfigError
from . import bench, demo, memory, sets, train
from .common import finish_parser, run


def version_text(prog: str = "trajmem") -> str:
    """``--version``: the version and whether the compiled re-score kernel is active."""
    from ..index.kernels import status

    return f"{prog} {__version__} (re-score kernel: {status()})"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trajmem", description="Trajectory memory for retrieval-based planners.")
    p.add_argument("--version", action="version", version=version_text())
    sub = p.add_subparsers(dest="command", required=True)
    for group in (demo, memory, sets, train, bench):
        group.register(sub)
    finish_parser(p, sub)
    return p


_WRITES: dict[str, tuple[str, ...]] = {
    "build": ("output",),
    "synth": ("output",),
    "search": ("out",),
    "dedup": ("output",),
    "vocab": ("output",),
    "augment": ("output",),
    "coverage": ("plot",),
}


def _check_outputs(args: argparse.Namespace) -> None:
    """Every file a command will write has an existing directory: said before any work."""
    for attr in _WRITES.get(str(getattr(args, "command", "")), ()):
        value = getattr(args, attr, None)
        if not value or "://" in str(value):
            continue
        parent = Path(os.path.abspath(value)).parent
        if not parent.is_dir():
            raise ConfigError(f"the directory {str(parent)!r} of {value!r} does not exist")
        if not os.access(parent, os.W_OK):
            raise ConfigError(f"the directory {str(parent)!r} of {value!r} is not writable")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    if not (sys.argv[1:] if argv is None else argv):
        parser.print_help()  # a bare ``trajmem``: what it can do
        return 0
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "bench" and args.batch is None:
        args.batch = [1, 64]
    return run("trajmem", args, lambda: _check_outputs(args))


if __name__ == "__main__":
    sys.exit(main())
