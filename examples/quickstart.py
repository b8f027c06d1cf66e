"""Build a memory from generated trajectories, search it, and print what the top-K reach.

Needs: the core install only.

    python examples/quickstart.py
"""

import trajmem

s = trajmem.synth.generate(20_000, seed=42)
enc = trajmem.encoders.FourierEncoder()
mem = trajmem.TrajectoryMemory.build(
    s.future, enc, metadata={"log": s.log, "scenario": s.scenario}, progress=False
)

held = trajmem.synth.generate(200, seed=7)
for producer in (trajmem.producers.OracleProducer(enc), trajmem.producers.ConstantVelocityProducer(enc)):
    res = mem.search(producer.produce(held), k=100)
    stats = trajmem.stats.candidate_stats(res, held.future, ks=(1, 10, 100))
    print(producer.name, {k: round(v, 3) for k, v in stats.items()})
