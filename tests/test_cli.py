"""The trajmem command end to end, in a temporary directory."""

import json
import subprocess
import sys

import pytest

from tests.conftest import WINDOWS, require
from trajmem.cli import main


def test_demo_on_generated_trajectories(tmp_path, capsys):
    rc = main(["demo", "--n", "3000", "--queries", "40", "--k", "50", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| oracle |" in out and "| constant_velocity |" in out
    report = json.loads((tmp_path / "demo.json").read_text())
    st = report["producers"]
    assert st["oracle"]["minADE@1"] < st["constant_velocity"]["minADE@1"]
    assert (tmp_path / "min_ade_vs_k.png").stat().st_size > 1000
    assert (tmp_path / "candidates_bev.png").stat().st_size > 1000


def test_demo_json_output(tmp_path, capsys):
    args = ["demo", "--n", "500", "--queries", "10", "--k", "20", "--out", str(tmp_path)]
    rc = main([*args, "--quiet", "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["memory_size"] == 500 and report["k"] == 20


def test_demo_on_real_windows(tmp_path, capsys):
    require(WINDOWS)
    rc = main(["demo", "--data", str(WINDOWS), "--queries", "100", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    assert "held-out logs" in capsys.readouterr().out


def test_errors_go_to_stderr_with_exit_code(tmp_path, capsys):
    rc = main(["demo", "--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "missing.npz" in err


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "trajmem.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "demo" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "trajmem.cli", "nonsense"], capture_output=True, text=True)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr


@pytest.mark.parametrize("n", ["0", "-5"])
def test_bad_sizes(tmp_path, capsys, n):
    rc = main(["demo", "--n", n, "--out", str(tmp_path), "--quiet"])
    assert rc == 2
    assert "positive integer" in capsys.readouterr().err


def test_train_encoder_command(tmp_path, capsys):
    pytest.importorskip("torch", reason="torch is not installed")
    require(WINDOWS)
    rc = main(
        [
            "train-encoder",
            "--data",
            str(WINDOWS),
            "--epochs",
            "1",
            "--max-steps",
            "3",
            "--out",
            str(tmp_path / "enc"),
            "--json",
            "--quiet",
            "--amp",
            "off",
        ]
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["steps"] == 3 and (tmp_path / "enc" / "model.safetensors").exists()
    assert {"kitti", "av2"} <= set(report["val_per_source"])
