"""Shared fixtures. Real data is read from ../shared/data relative to the repository root;
tests that need it skip with a clear reason when it is absent."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# no test ever downloads from a hub: Hugging Face's own offline switch, set before any import
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(os.environ.get("TRAJMEM_DATA", REPO.parent / "shared" / "data"))
WINDOWS = DATA_DIR / "real_windows.npz"
VOCAB = DATA_DIR / "vocab_nuplan_8192.npy"
# NAVSIM v2.2 and nuPlan-devkit are not on the registries: their real sources lie in
# ../shared/vendor and go on the path (appended, so nothing installed is shadowed)
VENDOR = Path(os.environ.get("TRAJMEM_VENDOR", REPO.parent / "shared" / "vendor"))
for _sub in ("navsim", "nuplan-devkit"):
    if (VENDOR / _sub).is_dir() and str(VENDOR / _sub) not in sys.path:
        sys.path.append(str(VENDOR / _sub))

settings.register_profile(
    "trajmem",
    derandomize=True,  # seeded: the same examples every run
    deadline=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile("trajmem")


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found at {path} (expected ../shared/data beside the repository)")
    return path


@pytest.fixture(scope="session")
def windows():
    from trajmem.data import load_windows

    return load_windows(require(WINDOWS))


@pytest.fixture(scope="session")
def vocab():
    return np.load(require(VOCAB), allow_pickle=False)


@pytest.fixture(scope="session")
def synth_set():
    from trajmem import synth

    return synth.generate(3000, seed=42)


@pytest.fixture(params=["compiled", "numpy"])
def kernel_mode(request, monkeypatch):
    """Run a test with the compiled re-score kernel and again with numpy's path alone (the
    kernel switched off): both must give the same canonical results."""
    from trajmem.index import kernels

    if request.param == "compiled":
        if not kernels.available():
            pytest.skip("the compiled kernel was not built here (no C compiler at install)")
    else:
        monkeypatch.setattr(kernels, "available", lambda: False)
        monkeypatch.setattr(kernels, "gather_dot64", lambda *a, **k: None)
    return request.param


@pytest.fixture
def ctrl_c_reaches_the_process():
    """SIGINT handled as in a terminal (KeyboardInterrupt), however pytest was started — a shell
    starts a background job or ``nohup`` with SIGINT ignored; given back afterwards."""
    import signal

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)
