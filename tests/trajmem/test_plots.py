"""Figures: drawn on matplotlib's object API (the user's backend untouched), into ``ax=`` or a
new figure, returned; saved only when a path is given."""

import numpy as np
import pytest

mpl = pytest.importorskip("matplotlib", reason="the plots extra is not installed")

import trajmem  # noqa: E402
from trajmem import plots  # noqa: E402


def test_plots_leave_the_backend_alone_draw_into_ax_and_return_the_figure(tmp_path):
    import matplotlib.pyplot as plt

    before = mpl.get_backend()
    mpl.use("svg")  # a non-Agg backend, as a notebook or a GUI would have
    try:
        fig, ax = plt.subplots()
        got = plots.plot_min_ade_vs_k({"oracle": ([1, 10], [1.0, 0.5])}, ax=ax)
        assert got is fig and mpl.get_backend() == "svg" and len(ax.lines) == 1
        s = trajmem.synth.generate(3, seed=42)
        bev = plots.plot_candidates_bev(s.future, s.future[0], tmp_path / "bev.png", k_searched=300)
        assert (tmp_path / "bev.png").stat().st_size > 0 and mpl.get_backend() == "svg"
        ax2 = bev.axes[0]
        assert ax2.get_title() == "top-300 candidates" and ax2.get_xlabel() == "x forward (m)"
        labels = [t.get_text() for t in ax2.get_legend().get_texts()]
        assert labels[0].startswith("candidates (top 3") and "ego (rear axle)" in labels
        # values as they are: the ground truth's last pose is drawn at its own (x, y)
        gt = next(line for line in ax2.lines if line.get_label() == "ground truth")
        np.testing.assert_allclose(gt.get_xydata()[-1], s.future[0][-1, :2])
        cov = plots.plot_coverage_vs_size({"a": ([10, 100], [0.2, 0.5])})
        assert cov.axes[0].get_ylabel() == "coverage @ 1 m ADE"
        plt.close("all")
    finally:
        mpl.use(before)


def test_search_results_print_as_one_line():
    s = trajmem.synth.generate(50, seed=42)
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future, enc, metadata={"log": s.log}, progress=False)
    res = mem.search(trajmem.OracleProducer(enc).produce(s), 5)
    text = repr(res)
    assert "\n" not in text and "queries=50" in text and "k=5" in text and "['log']" in text


def test_progress_bars_follow_tqdm_switches(capsys, monkeypatch):
    """``progress=True`` shows a bar only on a terminal, unless ``TQDM_DISABLE`` says otherwise;
    ``TQDM_DISABLE=1`` silences every bar; ``progress=False`` always does."""
    s = trajmem.synth.generate(64, seed=42)
    enc = trajmem.encoders.FourierEncoder()

    def bars(**env):
        monkeypatch.delenv("TQDM_DISABLE", raising=False)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        capsys.readouterr()
        trajmem.TrajectoryMemory.build(s.future, enc, progress=True, batch_size=16)
        return capsys.readouterr().err

    assert bars() == ""  # captured output is no terminal: no bar in a log
    assert "encoding" in bars(TQDM_DISABLE="0")  # asked for
    assert bars(TQDM_DISABLE="1") == ""
    capsys.readouterr()
    monkeypatch.setenv("TQDM_DISABLE", "0")
    trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
    assert capsys.readouterr().err == ""
