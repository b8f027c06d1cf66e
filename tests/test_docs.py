"""Every code block of the user documents runs as written (README.md, docs/, the packages'
READMEs): ``python`` blocks execute in order, one namespace per document; ``bash`` blocks run
from the repository root (on ../shared/data, skipped without it); blocks marked ``template``
(``bash template``, ``python template``) are not run, but every ``trajmem``/``trajmem-models``
line of them must parse with the real command-line parser, and Python templates must compile."""

from __future__ import annotations

import itertools
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import DATA_DIR, REPO

DOCS = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md")), REPO / "trajmem_models" / "README.md"]
FENCE = re.compile(r"^```(\w*)([^\n]*)\n(.*?)^```", re.S | re.M)


def blocks(path: Path) -> list[tuple[str, bool, str, int]]:
    """``(language, template, code, line)`` of every fenced block of a document."""
    text = path.read_text()
    out = []
    for m in FENCE.finditer(text):
        out.append((m.group(1), "template" in m.group(2), m.group(3), text[: m.start()].count("\n") + 1))
    return out


CASES = [
    pytest.param(doc, i, id=f"{doc.relative_to(REPO)}:{line}")
    for doc in DOCS
    for i, (lang, _, _, line) in enumerate(blocks(doc))
    if lang in ("python", "bash")
]


def _commands(code: str) -> list[list[str]]:
    """The shell lines of a block (continuations joined, comments dropped), split into words."""
    joined = re.sub(r"\\\n\s*", " ", code)
    out = []
    for line in joined.splitlines():
        line = line.split(" #", 1)[0].strip()
        if line and not line.startswith("#"):
            for part in re.split(r"\s*&&\s*", line):
                out.append(shlex.split(part))
    return out


def _parse(words: list[str]) -> None:
    if words[0] == "torchrun" and "-m" in words:  # torchrun ... -m MODULE ARGS: the module's parser
        at = words.index("-m")
        module = {"trajmem.cli": "trajmem", "trajmem_models.cli": "trajmem-models"}.get(words[at + 1])
        if module is None:
            raise AssertionError(f"torchrun runs an unknown module: {words[at + 1]}")
        words = [module, *words[at + 2 :]]
    if words[0] == "trajmem":
        from trajmem.cli import build_parser
    elif words[0] == "trajmem-models":
        from trajmem_models.cli import build_parser
    else:
        return
    build_parser().parse_args(words[1:])  # SystemExit on a wrong command or flag


@pytest.mark.parametrize(("doc", "index"), CASES)
def test_code_block_runs_as_written(doc, index, tmp_path, monkeypatch):
    all_blocks = blocks(doc)
    lang, template, code, _ = all_blocks[index]
    if lang == "bash":
        if template:
            for words in _commands(code):
                _parse(words)
            return
        if "../shared/data" in code and not DATA_DIR.exists():
            pytest.skip(f"the block reads ../shared/data, not found at {DATA_DIR}")
        env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=600)  # fmt: skip
        assert out.returncode == 0, f"{doc.name} block {index} failed:\n{out.stderr[-3000:]}"
        return
    if template:
        compile(code, f"{doc}:{index}", "exec")
        return
    if "../shared/data" in code and not DATA_DIR.exists():
        pytest.skip(f"the block reads ../shared/data, not found at {DATA_DIR}")
    if "navsim" in code.lower():
        pytest.importorskip("navsim", reason="NAVSIM's sources (../shared/vendor) are not on the path")
        for module in ("torch", "geopandas", "pyquaternion", "pytorch_lightning"):  # the navsim extra
            pytest.importorskip(
                module, reason=f"NAVSIM's imports need {module}: pip install 'trajmem[navsim]'"
            )
    if "av2" in code:
        pytest.importorskip("av2", reason="the av2 package is not installed (pip install 'trajmem[av2]')")
    monkeypatch.chdir(REPO)  # documents name ../shared/data relative to the repository root
    namespace: dict = {"__name__": f"doc_{doc.stem}"}
    for lang_b, template_b, code_b, _ in all_blocks[: index + 1]:  # a document's blocks build on each other
        if lang_b == "python" and not template_b:
            exec(compile(code_b, f"{doc}:{index}", "exec"), namespace)


def test_the_selection_tables_of_benchmarks_readme_are_the_committed_headline():
    """Every row of the selection tables in benchmarks/README.md that names a row of
    ``benchmarks/results/bench_selection.headline.json`` shows its figures (to the digits shown),
    and the README names the commit that produced them."""
    import json

    path = REPO / "benchmarks" / "results" / "bench_selection.headline.json"
    head = json.loads(path.read_text())
    text = (REPO / "benchmarks" / "README.md").read_text()
    section = text.split("## The selection stage under a protocol that cannot be tuned on the test set", 1)[1]
    section = section.split("\n## ", 1)[0]
    assert str(head["provenance"]["git"]).split("-dirty")[0][-7:] in section
    cells = {}
    for line in section.splitlines():
        if line.startswith("| ") and not line.startswith("| row") and "---" not in line:
            parts = [c.strip() for c in line.strip().strip("|").split("|")]
            cells[parts[0]] = parts[1:]
    rows = {r["row"]: r for r in head["test"]}
    shown = [name for name in rows if name in cells]
    assert len(shown) >= 5, f"the README shows {shown} of the committed rows"
    for name in shown:
        r, got = rows[name], cells[name]
        assert float(got[0]) == pytest.approx(r["PDMS"], abs=0.051), name
        assert got[1] == r["95% CI"], name
        for col, cell in zip(("NC", "DAC", "TTC", "C", "EP"), got[2:7]):
            assert float(cell) == pytest.approx(r[col], abs=0.051), (name, col)
    diffs = {n: d for n, d in head["differences"].items() if isinstance(d, dict)}
    for name, d in diffs.items():
        if name in cells:
            assert float(cells[name][0]) == pytest.approx(d["mean"], abs=0.051), name


def test_the_safety_closed_loop_table_of_benchmarks_readme_is_the_committed_headline():
    """The closed-loop table of the safety filter's fallbacks in benchmarks/README.md shows the
    rows of ``benchmarks/results/bench_safety_closed_loop.headline.json`` (collisions per km and
    the share of episodes with a collision, with their intervals, to the digits shown) and names
    the commit that produced them."""
    import json

    path = REPO / "benchmarks" / "results" / "bench_safety_closed_loop.headline.json"
    head = json.loads(path.read_text())
    section = _benchmarks_subsection("The brake fallback in closed loop")
    assert head["provenance"]["git"][:7] in section
    shown = _check_closed_loop_rows(section, head["rows"], {2: "collisions_per_km", 3: "collided"})
    assert len(shown) >= 16, f"the README shows {shown} of the committed rows"


def _benchmarks_subsection(heading: str) -> str:
    """The text of benchmarks/README.md under ``### heading`` up to the next ``###`` heading."""
    text = (REPO / "benchmarks" / "README.md").read_text()
    return text.split(f"### {heading}", 1)[1].split("\n### ", 1)[0]


def _short_commit(head: dict) -> str:
    """The abbreviated commit a headline JSON was written at (``-dirty`` dropped)."""
    return head["provenance"]["git"].split("-dirty")[0][:7]


def _check_closed_loop_rows(section: str, rows: list[dict], columns: dict[int, str]) -> set:
    """Every table line of ``section`` naming a row ``(env, driver)`` of ``rows`` shows, in the
    cells ``columns`` names (cell index → key), the row's mean and 95 % interval (``–`` where
    the row has none); returns the rows named."""
    by_name = {(r["env"], r["driver"]): r for r in rows}
    shown = set()
    for line in section.splitlines():
        parts = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(parts) <= max(columns) or (parts[0], parts[1]) not in by_name:
            continue
        r = by_name[(parts[0], parts[1])]
        shown.add((parts[0], parts[1]))
        for i, key in columns.items():
            if r[key] is None:
                assert parts[i] == "–", (parts[:2], key)
                continue
            mean, lo, hi = (float(x) for x in re.findall(r"[-\d.]+", parts[i]))
            assert mean == pytest.approx(r[key], abs=0.0051), (parts[:2], key)
            assert [lo, hi] == pytest.approx(r[key + "_ci"], abs=0.0051), (parts[:2], key)
    return shown


def test_the_planner_closed_loop_tables_of_benchmarks_readme_are_the_committed_headlines():
    """The closed-loop tables of the full planner trained on procedural roads in
    benchmarks/README.md show the rows of every committed
    ``benchmarks/results/bench_planner_closed_loop*.headline.json`` (collisions per km, the share
    of episodes with a collision and the share of plans the fallback decided, with their
    intervals, to the digits shown) and name the commit that produced each. Each headline's
    table is the first after the README names its file."""
    import json

    section = _benchmarks_subsection("The full planner trained on new roads")
    paths = sorted((REPO / "benchmarks" / "results").glob("bench_planner_closed_loop*.headline.json"))
    assert paths, "no committed closed-loop headline of the planner"
    for path in paths:
        head = json.loads(path.read_text())
        assert _short_commit(head) in section, path.name
        assert f"`benchmarks/results/{path.name}`" in section, f"the README does not name {path.name}"
        after = section.split(f"`benchmarks/results/{path.name}`", 1)[1].splitlines()
        start = next(i for i, line in enumerate(after) if line.startswith("|"))
        table = "\n".join(itertools.takewhile(lambda line: line.startswith("|"), after[start:]))
        columns = {2: "collisions_per_km", 3: "collided", 6: "fallback_plans"}
        shown = _check_closed_loop_rows(table, head["rows"], columns)
        missing = sorted({(r["env"], r["driver"]) for r in head["rows"]} - shown)
        assert not missing, f"the README does not show the rows {missing} of {path.name}"


def test_the_roads_selection_tables_of_benchmarks_readme_are_the_committed_headline():
    """The open-loop tables of the planner trained on procedural roads in benchmarks/README.md
    show, per row, the pooled PDMS and interval of
    ``benchmarks/results/bench_selection_roads.headline.json`` on new roads and on the training
    roads, and its paired differences, to the digits shown; the README names the run's commit."""
    import json

    head = json.loads((REPO / "benchmarks" / "results" / "bench_selection_roads.headline.json").read_text())
    section = _benchmarks_subsection("The full planner trained on new roads")
    assert _short_commit(head) in section
    tables = {
        "rows": ({r["row"]: r for r in head["test"]}, {r["row"]: r for r in head["test-same-roads table"]}),
        "diffs": (head["differences"], head["test-same-roads differences"]),
    }
    shown = {"rows": 0, "diffs": 0}
    for line in section.splitlines():
        parts = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(parts) != 3:
            continue
        for kind, (new, same) in tables.items():
            if parts[0] not in new or not isinstance(new[parts[0]], dict):
                continue
            shown[kind] += 1
            for cell, r in zip(parts[1:], (new[parts[0]], same[parts[0]])):
                mean, lo, hi = (float(x) for x in re.findall(r"[-+]?\d+\.\d+", cell.replace("–", " ")))
                if kind == "rows":
                    assert mean == pytest.approx(r["PDMS"], abs=0.051), parts[0]
                    assert [lo, hi] == [float(x) for x in r["95% CI"].split("-")], parts[0]
                else:
                    want = [r["mean"], r["lo"], r["hi"]]
                    assert [mean, lo, hi] == pytest.approx(want, abs=0.0051), parts[0]
    assert shown["rows"] >= 8 and shown["diffs"] >= 5, shown


def test_the_second_roads_training_of_benchmarks_readme_is_its_committed_headline():
    """The second training on procedural roads that benchmarks/README.md quotes in prose names
    its committed headlines and commit, and quotes its intent@1 and full-planner PDMS (with
    intervals), the paired full − intent@1 difference and the paired intent@1 − constant
    velocity of its K = 1 run on every test scene as the headlines have them."""
    import json

    path = REPO / "benchmarks" / "results" / "bench_selection_roads_b6a89c5.headline.json"
    head = json.loads(path.read_text())
    section = _benchmarks_subsection("The full planner trained on new roads")
    assert f"`benchmarks/results/{path.name}`" in section
    assert _short_commit(head) in section
    rows = {r["row"]: r for r in head["test"]}
    for name in ("intent, K=1", "cross-fit + geometry: full planner, K=300"):
        lo, hi = rows[name]["95% CI"].split("-")
        assert f"{rows[name]['PDMS']:.1f} ({lo}–{hi}" in section, name
    d = head["differences"]["cross-fit + geometry: full - intent@1"]
    assert f"{d['mean']:+.2f} ({d['lo']:+.2f} to {d['hi']:+.2f})" in section
    k1 = REPO / "benchmarks" / "results" / "bench_planner_open_loop_test_k1_b6a89c5.headline.json"
    assert f"`benchmarks/results/{k1.name}`" in section
    d = json.loads(k1.read_text())["differences"]["intent@1 - constant velocity"]
    quoted = f"{d['mean']:+.2f} ({d['lo']:+.2f} to {d['hi']:+.2f})".replace("-", "−")
    assert quoted in section
