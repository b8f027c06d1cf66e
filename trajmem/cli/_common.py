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
    """The windows of the command's input (:func:`add_data_args`), ``args.split`` applied."""
    if args.data:
        return read_scenes(args.data, args.split, hz=args.hz)
    progress = not getattr(args, "quiet", False)
    if args.scenarionet:
        from ..data import from_scenarionet

        w = from_scenarionet(args.scenarionet, tracks=args.tracks, progress=progress)
    else:
        from ..data.av2 import from_av2

        w = from_av2(args.av2, tracks=args.tracks, progress=progress)
    if args.split == "all":
        return w
    tr, te = split_by_log(w.log_keys, groups=w.source, seed=42)
    part = tr if args.split == "train" else te
    if not len(part):
        raise EmptyInputError(
            f"{data_name(args)} holds {len(set(w.log.tolist()))} scenario(s): the split by log leaves "
            f"no {args.split} part; pass --split all"
        )
    return w.subset(part)


#: where a missing module comes from: the extra that installs it
EXTRA_OF = {
    "torch": "torch",
    "safetensors": "torch",
    "sklearn": "reduced",
    "matplotlib": "plots",
    "faiss": "faiss",
    "shapely": "models",
    "scipy": "models",
    "transformers": "models",
    "highway_env": "sim",
    "gymnasium": "sim",
    "av2": "av2",
    "distributed": "dask",
    "dask": "dask",
    "fsspec": "dask",
}


def run(prog: str, args: argparse.Namespace, before: Callable[[], None] | None = None) -> int:
    """Run ``args.func(args)``: errors are one line on stderr with exit code 2 (a missing
    optional package names the extra to install; ``TRAJMEM_DEBUG=1`` shows the traceback),
    Ctrl-C exits 130."""
    import os
    import sys

    from ..errors import TrajmemError

    try:
        if before is not None:
            before()
        return int(args.func(args) or 0)
    except TrajmemError as exc:
        print(f"{prog} {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except ImportError as exc:
        if os.environ.get("TRAJMEM_DEBUG"):
            raise
        top = (getattr(exc, "name", None) or str(exc)).split(".")[0]
        extra = EXTRA_OF.get(top)
        hint = f": pip install 'trajmem[{extra}]'" if extra else ""
        print(f"{prog} {args.command}: error: {top} is not installed{hint}", file=sys.stderr)
        return 2
    except Exception as exc:  # one line, never a traceback (TRAJMEM_DEBUG=1 shows it)
        if os.environ.get("TRAJMEM_DEBUG"):
            raise
        detail = f"{os.strerror(exc.errno)}: " if isinstance(exc, OSError) and exc.errno else ""
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"{prog} {args.command}: error: {detail}{msg} ({type(exc).__name__})", file=sys.stderr)
        return 2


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


def finish_parser(parser: argparse.ArgumentParser, sub: Any) -> None:
    """What every command gets: its help line as its description, defaults shown in ``--help``,
    and ``--json`` / ``--quiet`` wherever it prints (added where a command lacks them)."""
    helps = {a.dest: a.help for a in sub._choices_actions}
    parser.formatter_class = argparse.ArgumentDefaultsHelpFormatter
    for name, sp in sub.choices.items():
        sp.formatter_class = argparse.ArgumentDefaultsHelpFormatter
        if not sp.description:
            sp.description = helps.get(name)
        have = {o for a in sp._actions for o in a.option_strings}
        if "--json" not in have:
            sp.add_argument("--json", action="store_true", help="print the result as JSON")
        if "--quiet" not in have:
            sp.add_argument("--quiet", action="store_true", help="no progress bars or notes")


def emit(args: Any, report: dict[str, Any], text: str) -> int:
    """Print ``report`` as JSON with ``--json``, else ``text``; exit code 0."""
    print(json.dumps(report, indent=2, default=float) if args.json else text)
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


def dask_client(address: str) -> Any:
    """A ``dask.distributed.Client`` for a scheduler address, or ``local:N`` for a LocalCluster
    of N worker processes on this machine."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--dask needs the 'dask' extra: pip install trajmem[dask]") from None
    if address.startswith("local:"):
        text = address.split(":", 1)[1] or "2"
        if not text.isdigit() or int(text) < 1:
            raise ConfigError(f"--dask local:N needs a positive number of workers N, got {address!r}")
        n = int(text)
        return Client(
            LocalCluster(n_workers=n, threads_per_worker=1, dashboard_address=None, silence_logs=40)
        )
    return Client(address)
