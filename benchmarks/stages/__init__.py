"""The stages of the simulated-scene benchmarks as functions (the scripts in ``benchmarks/`` are
short sequences of calls): :mod:`.scenes` (scenes by split, windows, labelling processes, the
memory's encoder), :mod:`.selection` (the selection protocol of ``bench_selection.py``),
:mod:`.sim_planner` (the planner table and closed loop of ``bench_sim_planner.py``)."""
