"""The CPU's abilities are detected and recorded, and a bf16 index on a CPU that would emulate
bf16 says so (a warning, its repr, ``trajmem info``) instead of running slowly in silence."""

import json

import numpy as np
import pytest

import trajmem
from trajmem.index import cpu


def test_cpu_features_are_read_and_summarised():
    f = cpu.features()
    assert set(f) == {"model", "flags", "bf16"} and isinstance(f["model"], str)
    assert set(f["flags"]) <= set(cpu.FLAGS)
    assert f["bf16"] in ("emulated", "unknown") or f["bf16"].startswith("native (")
    assert "bf16" in cpu.summary()


def test_info_prints_the_cpu(tmp_path, capsys):
    from trajmem.cli import main

    s = trajmem.synth.generate(200, seed=42)
    mem = trajmem.TrajectoryMemory.build(s.future, trajmem.encoders.FourierEncoder(), progress=False)
    mem.save(tmp_path / "m.h5")
    assert main(["info", str(tmp_path / "m.h5")]) == 0
    assert "this CPU" in capsys.readouterr().out
    assert main(["info", str(tmp_path / "m.h5"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cpu"]["bf16"] == cpu.features()["bf16"]


@pytest.mark.parametrize("bf16", ["emulated", "native (avx512_bf16)"])
def test_a_bf16_index_warns_where_bf16_is_emulated(monkeypatch, bf16):
    pytest.importorskip("torch")
    from trajmem.index import torch_index

    monkeypatch.setattr(torch_index, "cpu_features", lambda: {"model": "x", "flags": [], "bf16": bf16})
    keys = trajmem.keys.normalize(np.random.default_rng(42).standard_normal((500, 32)), "flat", (1, 32))
    if bf16 == "emulated":
        with pytest.warns(torch_index.PerformanceWarning, match="without bf16 instructions"):
            idx = torch_index.TorchBF16Index(keys)
    else:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error")
            idx = torch_index.TorchBF16Index(keys)
    assert f"bf16 {bf16}" in repr(idx)
