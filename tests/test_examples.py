"""Every example runs as a user would run it (a fresh process, from the repository root)."""

import subprocess
import sys

import pytest

from tests.conftest import REPO

EXAMPLES = sorted((REPO / "examples").glob("*.py"))
NEEDS = {"sharded_dask.py": "distributed", "approximate_index.py": "sklearn"}


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(path, tmp_path):
    if path.name in NEEDS:
        pytest.importorskip(NEEDS[path.name])
    out = subprocess.run([sys.executable, str(path)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip(), "an example says what it did"


#: per example, the extras it needs (its docstring says so)
EXTRAS = {"sharded_dask.py": ("dask",), "approximate_index.py": ("reduced",)}


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_names_its_extras_and_exits_in_one_line_without_them(path):
    from trajmem.util import EXTRA_MODULES

    doc = path.read_text().split('"""')[1]
    assert "Needs:" in doc, f"{path.name}: its docstring names what it needs"
    for extra in EXTRAS.get(path.name, ()):
        assert f"trajmem[{extra}]" in doc
        for module in EXTRA_MODULES[extra]:
            hide = (
                f"import sys, runpy; sys.modules[{module!r}] = None; "
                f"runpy.run_path({str(path)!r}, run_name='__main__')"
            )
            out = subprocess.run(
                [sys.executable, "-c", hide], cwd=REPO, capture_output=True, text=True, timeout=120
            )
            assert out.returncode == 2, (path.name, module, out.stderr[-2000:])
            lines = out.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("ConfigError:") and f"trajmem[{extra}]" in lines[0]
