"""The ``trajmem`` command: one module per group of commands. Errors go to stderr with exit
code 2 (one line; ``TRAJMEM_DEBUG=1`` shows the traceback); ``--json`` prints results as JSON."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .. import __version__
from ..errors import ConfigError, TrajmemError
from . import bench, demo, memory, sets, train


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trajmem", description="Trajectory memory for retrieval-based planners.")
    p.add_argument("--version", action="version", version=f"trajmem {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (demo, memory, sets, train, bench):
        group.register(sub)
    return p


_WRITES: dict[str, tuple[str, ...]] = {
    "build": ("output",),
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
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "bench" and args.batch is None:
        args.batch = [1, 64]
    try:
        _check_outputs(args)
        return int(args.func(args) or 0)
    except TrajmemError as exc:
        print(f"trajmem {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one line, never a traceback (TRAJMEM_DEBUG=1 shows it)
        if os.environ.get("TRAJMEM_DEBUG"):
            raise
        detail = f"{os.strerror(exc.errno)}: " if isinstance(exc, OSError) and exc.errno else ""
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"trajmem {args.command}: error: {detail}{msg} ({type(exc).__name__})", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
