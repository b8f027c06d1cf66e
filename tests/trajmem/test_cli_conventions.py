"""The command lines behave like the field's tools: defaults in every --help, a description per
command, --json/--quiet everywhere, one vocabulary across both CLIs, safe defaults, and a missing
optional package as one line naming the extra, exit code 2."""

from __future__ import annotations

import argparse
import builtins
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import trajmem
from trajmem.cli import build_parser as trajmem_parser
from trajmem.cli import main
from trajmem.cli.common import HelpFormatter
from trajmem.producers import PRODUCERS

REPO = Path(__file__).resolve().parents[2]


def _parsers():
    from trajmem_models.cli import build_parser as models_parser

    for top in (trajmem_parser(), models_parser()):
        sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
        yield top, sub


def test_every_command_has_a_description_defaults_in_help_and_json_and_quiet():
    for top, sub in _parsers():
        assert top.formatter_class is HelpFormatter
        for name, p in sub.choices.items():
            assert p.description, f"{top.prog} {name} has no description"
            assert p.formatter_class is HelpFormatter
            opts = {o for a in p._actions for o in a.option_strings}
            assert {"--json", "--quiet"} <= opts, f"{top.prog} {name}"
            for a in p._actions:
                if a.option_strings and a.dest != "help":
                    assert a.help, f"{top.prog} {name} {a.option_strings} has no help text"
            fmt = p.formatter_class(p.prog)
            for a in p._actions:  # every option with a default says it, once
                if a.option_strings and a.default not in (None, False, argparse.SUPPRESS):
                    assert "default" in fmt._get_help_string(a), f"{top.prog} {name} {a.option_strings}"


def test_one_vocabulary_across_both_commands():
    for _top, sub in _parsers():
        for name, p in sub.choices.items():
            for a in p._actions:
                if a.dest == "producer":  # the same producer names in both CLIs
                    assert tuple(a.choices) == PRODUCERS and a.default == "constant_velocity", name
                if "--k" in a.option_strings:  # --k is always neighbours (an int)
                    assert a.type is int and "centre" not in (a.help or ""), name
                assert "--queries" not in a.option_strings, f"{name}: --queries is gone (--n-queries, --data)"
    vocab = trajmem_parser()._subparsers._group_actions[0].choices["vocab"]
    assert "--centres" in {o for a in vocab._actions for o in a.option_strings}


def test_version_of_both_commands_reports_the_kernel(capsys):
    from trajmem_models.cli import main as models_main

    for run, prog in ((main, "trajmem"), (models_main, "trajmem-models")):
        with pytest.raises(SystemExit) as ex:
            run(["--version"])
        assert ex.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith(f"{prog} {trajmem.__version__}") and "re-score kernel:" in out


def test_the_package_names_no_path_into_shared():
    offenders = [
        f"{p.relative_to(REPO)}:{i + 1}"
        for root in ("trajmem", "trajmem_models")
        for p in (REPO / root).rglob("*.py")
        for i, line in enumerate(p.read_text().splitlines())
        if "../shared" in line or "shared/data" in line
    ]
    assert not offenders, offenders


@pytest.fixture
def memory_with_logs(tmp_path):
    s = trajmem.synth.generate(400, seed=3)
    np.savez(tmp_path / "traj.npz", trajectories=s.future)
    w = {"past": np.zeros((400, 4, 3), np.float32), "future": s.future, "speed": s.speed,
         "source": np.full(400, "synth"), "log": np.array([f"log{i // 20}" for i in range(400)]),
         "t": np.arange(400) * 0.5}  # fmt: skip
    np.savez(tmp_path / "w.npz", **w)
    assert main(["build", str(tmp_path / "m.h5"), "--data", str(tmp_path / "w.npz"), "--split", "all",
                 "--quiet"]) == 0  # fmt: skip
    return tmp_path


def test_stats_excludes_the_own_log_by_default_and_warns_when_told_not_to(memory_with_logs, capsys):
    d = memory_with_logs
    capsys.readouterr()
    args = ["stats", str(d / "m.h5"), "--data", str(d / "w.npz"), "--split", "train", "--k", "5", "--json"]
    assert main([*args, "--producer", "oracle"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["minADE@1"] > 0.0 and "warning" not in out.err  # its own rows are excluded
    assert main([*args, "--producer", "oracle", "--no-exclude-own-log"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["minADE@1"] == 0.0
    assert re.search(r"queries come from logs in the memory", out.err)


def test_queries_that_are_memory_rows_without_a_log_column_are_named(memory_with_logs, capsys):
    d = memory_with_logs
    assert main(["build", str(d / "t.h5"), "--data", str(d / "traj.npz"), "--quiet"]) == 0
    capsys.readouterr()
    args = ["search", str(d / "t.h5"), "--data", str(d / "traj.npz"), "--k", "3", "--limit", "4"]
    assert main([*args, "--producer", "oracle"]) == 0
    assert "4 of 4 queries are rows of the memory" in capsys.readouterr().err


def test_search_k_beyond_the_memory_is_an_error_not_clamped(memory_with_logs, capsys):
    d = memory_with_logs
    capsys.readouterr()
    rc = main(["search", str(d / "m.h5"), "--data", str(d / "w.npz"), "--split", "all", "--k", "401"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "k=401 is outside" in err[0]  # own log excluded: 1..380
    rc = main(["search", str(d / "m.h5"), "--data", str(d / "w.npz"), "--split", "all", "--k", "401",
               "--no-exclude-own-log", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "k=401 is outside" in err[0] and err[0].endswith("1..400")


def _without(monkeypatch, *modules, users=()):
    """Make ``modules`` unimportable (and forget ``users``, the modules that import them, so
    they are imported again and meet the gap; the originals come back after the test)."""
    real = builtins.__import__

    def fake(name, *a, **k):
        if name.split(".")[0] in modules:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    for m in list(sys.modules):
        if m.split(".")[0] in modules or any(m == u or m.startswith(u + ".") for u in users):
            monkeypatch.delitem(sys.modules, m)


def _one_line(capsys, rc, *says):
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0], err
    for s in says:
        assert s in err[0], err


def test_missing_optional_packages_are_one_line_naming_the_extra(memory_with_logs, capsys, monkeypatch):
    d = memory_with_logs
    capsys.readouterr()
    with monkeypatch.context() as m:
        _without(m, "sklearn", "faiss")
        _one_line(capsys, main(["vocab", str(d / "v.npz"), "--data", str(d / "traj.npz"), "--centres", "4"]),
                  "trajmem[")  # fmt: skip
        # a bare bench skips what is not installed
        assert (
            main(["bench", str(d / "m.h5"), "--k", "5", "--n-queries", "4", "--repeat", "1", "--json"]) == 0
        )
        assert [r["index"] for r in json.loads(capsys.readouterr().out)["indexes"]][0] == "flat"
    with monkeypatch.context() as m:
        _without(m, "torch")
        _one_line(
            capsys, main(["train-encoder", "--data", str(d / "w.npz"), "--max-steps", "1"]), "trajmem[torch]"
        )
    from trajmem_models.cli import main as models_main

    (d / "scenes").mkdir()
    with monkeypatch.context() as m:
        _without(m, "shapely", users=("trajmem_models.labels", "trajmem_models.vector_scene"))
        rc = models_main(["label", "--scenes", str(d / "scenes"), "--memory", str(d / "m.h5"), "--out",
                          str(d / "l.h5")])  # fmt: skip
        _one_line(capsys, rc, "shapely", "trajmem[models]")


def test_label_without_a_memory_names_the_missing_argument(tmp_path, capsys, monkeypatch):
    from trajmem_models.cli import main as models_main

    monkeypatch.delenv("TRAJMEM_DATA", raising=False)
    (tmp_path / "scenes").mkdir()
    rc = models_main(["label", "--scenes", str(tmp_path / "scenes"), "--out", str(tmp_path / "l.h5")])
    err = capsys.readouterr().err
    assert rc == 2 and "--memory" in err and "--data" in err and "shared" not in err


def test_a_failed_training_command_leaves_no_empty_checkpoint_folder(memory_with_logs, capsys, monkeypatch):
    pytest.importorskip("torch")
    d = memory_with_logs
    monkeypatch.setenv("TRAJMEM_CACHE", str(d / "cache"))
    rc = main(["train-encoder", "--data", str(d / "w.npz"), "--lr", "-1", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "lr" in err[0]
    assert not (d / "cache" / "encoders").exists()  # the default checkpoint folder was never made


def _strict(text: str):
    def refuse(c):
        raise AssertionError(f"not strict JSON: {c}")

    return json.loads(text, parse_constant=refuse)


def test_every_json_output_is_strict_json(tmp_path, capsys):
    w = tmp_path / "w.npz"
    m = tmp_path / "m.h5"
    runs = [
        ["synth", str(w), "--n", "400"],
        ["build", str(m), "--data", str(w), "--split", "all"],
        ["info", str(m)],
        ["search", str(m), "--data", str(w), "--k", "5", "--limit", "3"],
        ["stats", str(m), "--data", str(w), "--k", "5", "--limit", "3"],
        ["dedup", str(tmp_path / "d.npz"), "--data", str(w), "--tolerance", "0.1"],
        ["augment", str(tmp_path / "a.npz"), "--data", str(w)],
        ["coverage", str(m), "--data", str(w)],
        ["bench", str(m), "--k", "5", "--n-queries", "4", "--repeat", "1", "--index", "flat"],
        ["demo", "--n", "300", "--n-queries", "10", "--k", "10", "--out", str(tmp_path / "demo")],
    ]
    for words in runs:
        capsys.readouterr()
        if words[0] == "demo":
            pytest.importorskip("matplotlib")
        assert main([*words, "--json", "--quiet"]) == 0, words
        _strict(capsys.readouterr().out)
