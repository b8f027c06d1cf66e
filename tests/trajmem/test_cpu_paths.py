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
@pytest.mark.parametrize("spec", ["torch:bfloat16", "torch:bfloat16-pca"])
def test_the_bf16_indexes_scan_in_float32_where_bf16_is_emulated_and_stay_exact(monkeypatch, bf16, spec):
    """precision='auto' (the default): bf16 where the CPU has bf16 instructions, float32 where
    torch would emulate bf16 (no warning: nothing is slow); the choice is in the repr and the
    capabilities, and the shortlist's certificate holds in either precision (results equal
    the flat index's). Asking for bfloat16 where it is emulated warns."""
    import warnings

    pytest.importorskip("torch")
    from trajmem.index import capabilities, torch_index

    monkeypatch.setattr(torch_index, "cpu_features", lambda: {"model": "x", "flags": [], "bf16": bf16})
    rng = np.random.default_rng(42)
    keys = rng.standard_normal((3000, 64)).astype(np.float32)
    keys[:, :4] += 3.0  # a common direction, as trajectory keys have: centring matters
    mem = trajmem.TrajectoryMemory.from_keys(keys, np.zeros((3000, 8, 3), np.float32), fingerprint="sha256:c")
    params = {"dim": 16} if spec.endswith("pca") else {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", torch_index.PerformanceWarning)
        idx = mem.add_index(spec, name="auto", **params)
    want = "float32" if bf16 == "emulated" else "bfloat16"
    assert idx.precision == want and f"scan {want}" in repr(idx) and f"bf16 {bf16}" in repr(idx)
    caps = capabilities(idx)
    assert caps.precision == want and caps.native and caps.exact
    q = mem.keys[rng.choice(3000, 40, replace=False)] + 0.05 * rng.standard_normal((40, 64)).astype(
        np.float32
    )
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    exact = mem.search(q, 50, fingerprint="sha256:c")
    got = mem.search(q, 50, index="auto", fingerprint="sha256:c")
    assert np.array_equal(got.ids, exact.ids) and np.array_equal(got.scores, exact.scores)
    forced = mem.add_index(spec, name="f32", precision="float32", **params)
    got = mem.search(q, 50, index="f32", fingerprint="sha256:c")
    assert forced.precision == "float32" and np.array_equal(got.ids, exact.ids)
    assert np.array_equal(got.scores, exact.scores)
    if bf16 == "emulated":
        with pytest.warns(torch_index.PerformanceWarning, match="without bf16 instructions"):
            slow = mem.add_index(spec, name="bf", precision="bfloat16", **params)
        assert not capabilities(slow).native and capabilities(slow).precision == "bfloat16"
    with pytest.raises(trajmem.errors.ConfigError, match="precision must be one of"):
        mem.add_index(spec, name="bad", precision="fp8", **params)
