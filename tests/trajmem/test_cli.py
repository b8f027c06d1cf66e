"""The trajmem command end to end, in a temporary directory."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import trajmem
from tests.conftest import WINDOWS, require
from trajmem.cli import main


def test_demo_on_generated_trajectories(tmp_path, capsys):
    rc = main(["demo", "--n", "3000", "--n-queries", "40", "--k", "50", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| oracle |" in out and "| constant_velocity |" in out
    report = json.loads((tmp_path / "demo.json").read_text())
    st = report["producers"]
    assert st["oracle"]["minADE@1"] < st["constant_velocity"]["minADE@1"]
    assert (tmp_path / "min_ade_vs_k.png").stat().st_size > 1000
    assert (tmp_path / "candidates_bev.png").stat().st_size > 1000


def test_demo_json_output(tmp_path, capsys):
    args = ["demo", "--n", "500", "--n-queries", "10", "--k", "20", "--out", str(tmp_path)]
    rc = main([*args, "--quiet", "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["memory_size"] == 500 and report["k"] == 20


def test_demo_on_real_windows(tmp_path, capsys):
    require(WINDOWS)
    rc = main(["demo", "--data", str(WINDOWS), "--n-queries", "100", "--out", str(tmp_path), "--quiet"])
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
            "--dropout",
            "0",
            "--lr",
            "1e-3",
            "--batch-size",
            "64",
            "--mirror",
        ]
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["steps"] == 3 and (tmp_path / "enc" / "model.safetensors").exists()
    saved = json.loads((tmp_path / "enc" / "config.json").read_text())
    assert saved["config"]["dropout"] == 0.0
    assert saved["training"]["train_config"]["lr"] == 1e-3
    assert saved["training"]["train_config"]["batch_size"] == 64
    w = trajmem.data.load_windows(WINDOWS)
    train_idx, _ = trajmem.data.split_by_log(w.log_keys, groups=w.source, seed=42)
    assert report["n_train"] == 2 * len(train_idx)  # --mirror
    assert {"kitti", "av2"} <= set(report["val_per_source"])


def test_build_search_stats_end_to_end(tmp_path, capsys):
    require(WINDOWS)
    mem = tmp_path / "m.h5"
    assert main(["build", str(mem), "--data", str(WINDOWS), "--quiet"]) == 0
    assert main(["info", str(mem), "--json"]) == 0
    capsys.readouterr()
    rc = main(
        [
            "stats",
            str(mem),
            "--data",
            str(WINDOWS),
            "--producer",
            "constant_velocity",
            "--k",
            "50",
            "--limit",
            "40",
            "--json",
        ]
    )
    assert rc == 0
    st = json.loads(capsys.readouterr().out)
    assert st["minADE@50"] <= st["minADE@1"] and 0 <= st["coverage@2m"] <= 1
    out = tmp_path / "r.npz"
    assert (
        main(["search", str(mem), "--data", str(WINDOWS), "--limit", "5", "--k", "7", "--out", str(out)]) == 0
    )
    with np.load(out) as r:
        assert r["ids"].shape == (5, 7)
    # the own-log exclusion on a memory that holds the scenes' logs
    assert (
        main(
            [
                "search",
                str(mem),
                "--data",
                str(WINDOWS),
                "--split",
                "train",
                "--limit",
                "3",
                "--k",
                "5",
                "--no-exclude-own-log",
                "--json",
            ]
        )
        == 0
    )


def test_cli_error_paths(tmp_path, capsys):
    require(WINDOWS)
    mem = tmp_path / "m.zarr"
    assert main(["build", str(mem), "--data", str(WINDOWS), "--encoder", "coordinate", "--quiet"]) == 0
    capsys.readouterr()
    # missing file
    assert main(["stats", str(tmp_path / "none.h5"), "--data", str(WINDOWS)]) == 2
    assert "does not exist" in capsys.readouterr().err
    # wrong encoder
    assert main(["stats", str(mem), "--data", str(WINDOWS), "--encoder", "fourier", "--limit", "5"]) == 2
    assert "re-encode" in capsys.readouterr().err
    # corrupted file
    chunk = next(p for p in sorted((mem / "v000001" / "keys" / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[10] ^= 0xFF
    chunk.write_bytes(bytes(data))
    assert main(["search", str(mem), "--data", str(WINDOWS), "--limit", "5"]) == 2
    err = capsys.readouterr().err
    assert "'keys'" in err and "checksum" in err
    # missing data file
    assert main(["build", str(tmp_path / "x.h5"), "--data", str(tmp_path / "none.npz")]) == 2


def test_construction_commands(tmp_path, capsys):
    require(WINDOWS)
    d, v, a = tmp_path / "d.npz", tmp_path / "v.npz", tmp_path / "a.npz"
    assert main(["dedup", str(d), "--data", str(WINDOWS), "--tolerance", "0.5", "--json", "--quiet"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["kept"] < rep["input"] == 4460
    with np.load(d) as z:
        assert z["counts"].sum() == 4460 and len(z["trajectories"]) == rep["kept"]
    assert main(["vocab", str(v), "--data", str(WINDOWS), "--centres", "32", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["centres"] == 32
    assert main(["vocab", str(tmp_path / "big.npz"), "--data", str(WINDOWS), "--centres", "500"]) == 2
    assert "39 per centre" in capsys.readouterr().err
    assert main(["augment", str(a), "--data", str(d), "--include-original", "--json"]) == 0
    capsys.readouterr()
    mem = tmp_path / "m.h5"
    assert main(["build", str(mem), "--data", str(v), "--quiet"]) == 0  # a trajectory set builds too
    capsys.readouterr()
    import trajmem

    assert "cluster_size" in trajmem.TrajectoryMemory.load(mem).metadata  # provenance travels
    assert main(["build", str(tmp_path / "d.h5"), "--data", str(d), "--quiet"]) == 0
    assert trajmem.TrajectoryMemory.load(tmp_path / "d.h5").counts.sum() == 4460
    capsys.readouterr()
    png = tmp_path / "cov.png"
    rc = main(
        [
            "coverage",
            str(d),
            str(v),
            str(a),
            str(mem),
            "--data",
            str(WINDOWS),
            "--plot",
            str(png),
            "--json",
            "--quiet",
        ]
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    rows = report["memories"]
    assert report["plot"] == str(png)  # it says which file it wrote
    cov = {Path(r["memory"]).name: r["coverage@1m"] for r in rows}
    assert cov["v.npz"] == cov["m.h5"] and cov["a.npz"] >= cov["d.npz"]
    assert png.stat().st_size > 1000
    assert main(["dedup", str(tmp_path / "x.txt"), "--data", str(WINDOWS)]) == 2  # outputs are .npz sets


@pytest.fixture
def cli_files(tmp_path):
    s = trajmem.synth.generate(120, seed=1)
    np.save(tmp_path / "traj.npy", s.future)
    np.save(tmp_path / "obj.npy", np.array([1, "a", None], dtype=object), allow_pickle=True)
    np.savez(tmp_path / "obj.npz", trajectories=np.array([None] * 3, dtype=object))
    from trajmem.cli import main

    assert main(["build", str(tmp_path / "m.h5"), "--data", str(tmp_path / "traj.npy"), "--split", "all",
                 "--quiet"]) == 0  # fmt: skip
    return tmp_path


@pytest.mark.parametrize(
    "argv,says",
    [
        ("build {d}/nodir/m.h5 --data {d}/traj.npy --split all", "does not exist"),
        ("search {d}/m.h5 --data {d}/traj.npy --split all --out {d}/nodir/x.npz", "does not exist"),
        ("dedup {d}/nodir/d.npz --data {d}/traj.npy", "does not exist"),
        ("vocab {d}/nodir/v.npz --data {d}/traj.npy --centres 4", "does not exist"),
        (
            "coverage {d}/traj.npy --data {d}/traj.npy --plot {d}/nodir/c.png",
            "does not exist",
        ),
        ("build {d}/x.h5 --data {d}/obj.npy --split all", "cannot read"),
        ("build {d}/x.h5 --data {d}/obj.npz --split all", "cannot read"),
        ("build {d}/s --data {d}/traj.npy --split all --dask local:abc", "positive number of workers"),
        ("build {d}/s --data {d}/traj.npy --split all --dask local:0", "positive number of workers"),
        ("build {d}/m.h5 --data {d}/traj.npy --split all", "--overwrite"),
        ("info {d}/missing.h5", "does not exist"),
    ],
)
def test_every_cli_error_is_one_line_and_exit_2(cli_files, capsys, argv, says):
    from trajmem.cli import main

    capsys.readouterr()
    rc = main(argv.format(d=cli_files).split() + (["--quiet"] if argv.startswith(("build", "dedup")) else []))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and says in err[0] and "Traceback" not in err[0], err
