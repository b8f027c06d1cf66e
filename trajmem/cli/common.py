"""What the commands share: the data arguments, one-line errors, reports, the Dask client,
encoders of memories, and the finishing touches every parser gets."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

import numpy as np

from ..data import Windows, read_scenes, split_by_log, write_trajectory_set
from ..encoders import by_name
from ..errors import ConfigError, EmptyInputError

SPLITS = ("train", "test", "all")


def add_data_args(p: argparse.ArgumentParser, *, split: str, what: str) -> None:
    """The input data of a command, taken the same way everywhere: ``--data FILE``, or a
    ScenarioNet / Argoverse 2 source, and the part of its split by log (``--split``)."""
    g = p.add_argument_group(f"{what} (one of --data, --scenarionet, --av2)")
    src = g.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--data",
        metavar="FILE",
        help="a windows .npz (real_windows.npz schema), a trajectory set .npz, or trajectories "
        ".npy ((N, 8, 3) poses, or an (N, 40, 3) vocabulary at --hz)",
    )
    src.add_argument(
        "--scenarionet", metavar="PATH", help="a ScenarioNet scenario .pkl or a directory of them"
    )
    src.add_argument(
        "--av2",
        metavar="PATH",
        help="an Argoverse 2 motion-forecasting scenario folder, or a directory of them (trajmem[av2])",
    )
    g.add_argument(
        "--tracks",
        choices=("ego", "vehicles"),
        default="ego",
        help="with --scenarionet/--av2: windows of the ego, or of every vehicle track too",
    )
    g.add_argument(
        "--split",
        choices=SPLITS,
        default=split,
        help="which part of the seeded split by log (20%% of each source's logs held out)",
    )
    g.add_argument("--hz", type=float, default=10.0, help="sampling rate of an (N, 40, 3) vocabulary")


def data_name(args: Any) -> str:
    """The input as the user gave it (for reports)."""
    return str(args.data or args.scenarionet or args.av2)


def read_data(args: Any) -> Windows:
    """The windows of the command's input (:func:`add_data_args`), ``args.split`` applied (a
    note on stderr says what the split held out)."""
    if args.data:
        w = read_scenes(args.data, "all", hz=args.hz)
        if not w.has_history or args.split == "all":
            return w  # bare trajectories: every row its own log, nothing to split
    else:
        progress = not getattr(args, "quiet", False)
        if args.scenarionet:
            from ..data import from_scenarionet

            w = from_scenarionet(args.scenarionet, tracks=args.tracks, progress=progress)
        else:
            from ..data.av2 import from_av2

            w = from_av2(args.av2, tracks=args.tracks, progress=progress)
        if args.split == "all":
            return w
    tr, te = split_by_log(w, seed=42)
    part = tr if args.split == "train" else te
    if not len(part):
        own = (
            " (and, to query a memory of these same scenarios, --no-exclude-own-log)"
            if getattr(args, "command", "") in ("search", "stats", "coverage")
            else ""
        )
        raise EmptyInputError(
            f"{data_name(args)} holds {len(set(w.log_keys.tolist()))} log(s): the split by log leaves "
            f"no {args.split} part; pass --split all{own}"
        )
    split_note(args, w, part)
    return w.subset(part)


def own_logs(scenes: Windows, column: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """The scenes' log identities in the spelling of a memory's ``log`` ``column`` and which
    scenes' logs the memory holds: ``(values or None, shared (B,) bool)``. ``Windows.log`` is
    what memories hold; memories written before that hold ``source/log``, and are matched in
    that spelling. ``values`` is ``None`` when no scene's log is in the memory."""
    known = np.unique(np.asarray(column).astype(str))
    for values in (scenes.log.astype(str), scenes.log_keys):
        shared = np.isin(values, known)
        if shared.any():
            return values, shared
    return None, np.zeros(len(scenes), bool)


def rows_of(trajectories: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """``(B,)`` bool: which ``queries (B, T, 3)`` equal, as float32 bytes, a row of
    ``trajectories (N, T, 3)`` (all ``False`` where the shapes differ)."""
    rows = np.ascontiguousarray(np.asarray(trajectories), np.float32).reshape(len(trajectories), -1)
    q = np.ascontiguousarray(np.asarray(queries), np.float32).reshape(len(queries), -1)
    if rows.shape[1] != q.shape[1] or not len(rows):
        return np.zeros(len(q), bool)
    view = np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))
    return np.isin(q.view(view).ravel(), rows.view(view).ravel())


def split_note(args: Any, w: Windows, part: np.ndarray) -> None:
    """Say on stderr what a train/test split by log held out (not with --quiet / --json)."""
    import sys

    if getattr(args, "quiet", False) or getattr(args, "json", False):
        return
    logs = set(w.log_keys.tolist())
    kept = set(w.log_keys[part].tolist())
    print(
        f"trajmem {args.command}: {args.split} split: {len(kept):,} of {len(logs):,} logs, "
        f"{len(w) - len(part):,} windows held out (--split all for every window)",
        file=sys.stderr,
    )


#: the distribution that installs an importable module (where the two names differ or a
#: missing module cannot be looked up: it is not installed)
DISTRIBUTION_OF = {
    "sklearn": "scikit-learn",
    "faiss": "faiss-cpu",
    "highway_env": "highway-env",
    "distributed": "dask",
    "pytorch_lightning": "pytorch-lightning",
    "cv2": "opencv-python-headless",
    "PIL": "pillow",
    "yaml": "pyyaml",
}

#: extras tried first for a missing module, by command (the extra the command is made for)
COMMAND_EXTRA = {"sim": "sim", "demo": "plots"}


def _requirement_name(req: str) -> tuple[str, str | None]:
    """``("name", extra or None)`` of a ``Requires-Dist`` line (``name[x]>=1; extra == "e"``)."""
    import re

    spec, _, marker = req.partition(";")
    m = re.match(r"\s*([A-Za-z0-9_.\-]+)(\[([^\]]*)\])?", spec)
    name = m.group(1).lower().replace("_", "-") if m else spec.strip().lower()
    em = re.search(r"extra\s*==\s*[\'\"]([^\'\"]+)[\'\"]", marker)
    inner = m.group(3) if m and m.group(3) else None
    return (f"{name}[{inner}]" if inner else name), (em.group(1) if em else None)


def extras_with(distribution: str) -> list[str]:
    """The extras of the installed ``trajmem`` whose requirements (followed through
    ``trajmem[...]`` references) contain ``distribution``, smallest first; ``[]`` when the
    metadata cannot be read."""
    from importlib import metadata

    try:
        reqs = metadata.requires("trajmem") or []
    except metadata.PackageNotFoundError:
        return []
    direct: dict[str, set[str]] = {}
    for r in reqs:
        name, extra = _requirement_name(r)
        if extra is not None:
            direct.setdefault(extra, set()).add(name)

    def closure(extra: str, seen: frozenset[str] = frozenset()) -> set[str]:
        out: set[str] = set()
        for name in direct.get(extra, ()):
            if name.startswith("trajmem[") and name[8:-1] not in seen:
                for sub in name[8:-1].split(","):
                    out |= closure(sub.strip(), seen | {extra})
            else:
                out.add(name.split("[")[0])
        return out

    want = distribution.lower().replace("_", "-")
    sizes = {e: closure(e) for e in direct}
    return sorted((e for e, names in sizes.items() if want in names), key=lambda e: (len(sizes[e]), e))


def extra_hint(module: str, command: str = "", prog: str = "trajmem") -> str | None:
    """The extra to install for a missing top-level ``module``: the command's own extra where it
    holds the module (``trajmem-models`` commands: ``models``, ``sim`` for ``sim``), else the
    smallest extra that does (read from the installed metadata)."""
    dist = DISTRIBUTION_OF.get(module, module)
    extras = extras_with(dist)
    if not extras:
        return None
    own = COMMAND_EXTRA.get(command) or ("models" if prog == "trajmem-models" else None)
    return own if own in extras else extras[0]


def run(prog: str, args: argparse.Namespace, before: Callable[[], None] | None = None) -> int:
    """Run ``args.func(args)``: errors are one line on stderr with exit code 2 (a missing
    optional package names the extra to install; ``TRAJMEM_DEBUG=1`` prints the traceback of
    every error before that line), Ctrl-C exits 130."""
    import os
    import sys
    import traceback

    from ..errors import TrajmemError

    def fail(text: str) -> int:
        if os.environ.get("TRAJMEM_DEBUG"):
            traceback.print_exc()
        print(f"{prog} {args.command}: error: {text}", file=sys.stderr)
        return 2

    try:
        check_numbers(args)
        if before is not None:
            before()
        return int(args.func(args) or 0)
    except TrajmemError as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except ImportError as exc:
        top = (getattr(exc, "name", None) or str(exc)).split(".")[0]
        extra = extra_hint(top, str(getattr(args, "command", "")), prog)
        hint = f": pip install 'trajmem[{extra}]'" if extra else ""
        return fail(f"{top} is not installed{hint}")
    except Exception as exc:  # one line, never a traceback (TRAJMEM_DEBUG=1 shows it)
        detail = f"{os.strerror(exc.errno)}: " if isinstance(exc, OSError) and exc.errno else ""
        msg = " ".join(str(exc).split()) or type(exc).__name__
        return fail(f"{detail}{msg} ({type(exc).__name__})")


def table(report: dict[str, Any]) -> str:
    """A report as an aligned two-column table (nested mappings one level deep as
    ``outer.inner``; floats with 4 significant digits)."""
    rows: list[tuple[str, str]] = []

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, list | tuple) and len(v) > 6:
            return f"[{len(v)} values]"
        return str(v)

    for k, v in report.items():
        if isinstance(v, dict):
            rows += [(f"{k}.{k2}", cell(v2)) for k2, v2 in v.items() if not isinstance(v2, dict)]
        else:
            rows.append((str(k), cell(v)))
    width = max((len(k) for k, _ in rows), default=0)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults shown once: not where the help already says its default, not for a required
    option or a positional, not for a flag (``False``) or an unset option (``None``)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            "default" in text
            or action.required
            or not action.option_strings
            or action.default in (None, False, argparse.SUPPRESS)
            or isinstance(action, argparse._StoreTrueAction)
        ):
            return text
        return super()._get_help_string(action) or text


#: numeric options that may be 0 (every other integer option must be at least 1)
ZERO_ALLOWED = {"--limit", "--seed", "--show", "--tolerance", "--dropout", "--ego-row"}
#: numeric options that are fractions in [0, 1]
FRACTIONS = {"--dropout", "--ego-row"}


def check_numbers(args: argparse.Namespace) -> None:
    """Every numeric option of the command (recorded by :func:`finish_parser`) is a finite
    number, at least 1 for an integer or above 0 for a float, 0 allowed for
    :data:`ZERO_ALLOWED`, within [0, 1] for :data:`FRACTIONS`; else a :class:`ConfigError`
    naming the option and the value (one line, exit code 2)."""
    for dest, option, kind in getattr(args, "_numeric", ()):
        given = getattr(args, dest, None)
        zero = option in ZERO_ALLOWED
        what = ("a non-negative" if zero else "a positive") + (" integer" if kind == "int" else " number")
        for value in given if isinstance(given, (list, tuple)) else [given]:  # nargs / append options
            if value is None:
                continue
            if kind == "float" and not np.isfinite(value):
                raise ConfigError(f"{option} must be {what}, got {value!r}")
            if value < 0 or (value == 0 and not zero):
                raise ConfigError(f"{option} must be {what}, got {value!r}")
            if option in FRACTIONS and value > 1:
                raise ConfigError(f"{option} must be a fraction in [0, 1], got {value!r}")


def to_json(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` that always writes strict JSON: NaN and infinities become ``null``, numpy
    scalars and arrays plain numbers and lists."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not np.isfinite(v):
            return None
        return v

    return json.dumps(clean(obj), allow_nan=False, default=str, **kwargs)


def finish_parser(parser: argparse.ArgumentParser, sub: Any) -> None:
    """What every command gets: its help line as its description, defaults shown once in
    ``--help`` (:class:`HelpFormatter`), and ``--json`` / ``--quiet`` wherever it prints (added
    where a command lacks them)."""
    helps = {a.dest: a.help for a in sub._choices_actions}
    parser.formatter_class = HelpFormatter
    for name, sp in sub.choices.items():
        sp.formatter_class = HelpFormatter
        numeric = [  # every numeric option, checked before the command runs (check_numbers)
            (a.dest, a.option_strings[0], a.type.__name__)
            for a in sp._actions
            if a.type in (int, float) and a.option_strings and not a.choices
        ]
        sp.set_defaults(_numeric=numeric)
        if not sp.description:
            sp.description = helps.get(name)
        have = {o for a in sp._actions for o in a.option_strings}
        if "--json" not in have:
            sp.add_argument("--json", action="store_true", help="print the result as JSON")
        if "--quiet" not in have:
            sp.add_argument("--quiet", action="store_true", help="no progress bars or notes")


def emit(args: Any, report: dict[str, Any], text: str) -> int:
    """Print ``report`` as JSON with ``--json``, else ``text``; exit code 0."""
    print(to_json(report, indent=2) if args.json else text)
    return 0


def transform_set(args: Any, work: Callable[[np.ndarray], tuple[np.ndarray, dict, dict, str]]) -> int:
    """The read → transform → write → report skeleton of the trajectory-set commands: read
    the input data (:func:`read_data`), ``work(trajectories)`` returns the trajectories to write,
    their provenance columns, the report and its text; written atomically to ``args.output``."""
    traj = read_data(args).future
    out, provenance, report, text = work(traj)
    write_trajectory_set(args.output, out, **provenance)
    return emit(
        args,
        {"data": data_name(args), "input": len(traj), **report, "output": args.output},
        f"{text} -> {args.output}",
    )


def memory_encoder(memory: Any, override: str | None) -> Any:
    """The encoder of ``memory`` (rebuilt from its header), or ``override`` by name."""
    from ..encoders import from_config

    if override:
        return by_name(override)
    return from_config(memory.encoder_config or {})


def add_worker_memory(parser: Any) -> None:
    """``--worker-memory``: the memory of each local Dask worker (``local:N``)."""
    parser.add_argument(
        "--worker-memory",
        default=None,
        metavar="BYTES",
        help="memory limit of each worker of --dask local:N (e.g. 2GB); a worker keeps loaded shards "
        "within half of it (least recently used ones leave first)",
    )


def dask_client(address: str, worker_memory: str | None = None) -> Any:
    """A ``dask.distributed.Client`` for a scheduler address, or ``local:N`` for a LocalCluster
    of N worker processes on this machine (each limited to ``worker_memory``, e.g. ``"2GB"``;
    a worker keeps loaded shards within half of its limit)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--dask needs the 'dask' extra: pip install trajmem[dask]") from None
    if address.startswith("local:"):
        text = address.split(":", 1)[1] or "2"
        if not text.isdigit() or int(text) < 1:
            raise ConfigError(f"--dask local:N needs a positive number of workers N, got {address!r}")
        n = int(text)
        limit: Any = "auto"
        if worker_memory is not None:
            from dask.utils import parse_bytes

            try:
                limit = parse_bytes(worker_memory)
            except (ValueError, TypeError):
                raise ConfigError(
                    f"--worker-memory must be bytes such as 2GB, got {worker_memory!r}"
                ) from None
            if limit <= 0:
                raise ConfigError(f"--worker-memory must be positive, got {worker_memory!r}")
        return Client(
            LocalCluster(
                n_workers=n, threads_per_worker=1, dashboard_address=None, silence_logs=40, memory_limit=limit
            )
        )
    if worker_memory is not None:
        raise ConfigError("--worker-memory sets the workers of --dask local:N; a running cluster has its own")
    return Client(address)
