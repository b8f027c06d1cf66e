"""An approximate index next to exact search: build it, search through it, measure recall@k.

Needs: trajmem[reduced] (scikit-learn, the PCA index); trajmem[faiss] optional (FAISS IVF rows).

python examples/approximate_index.py
"""

import trajmem
import trajmem.util

trajmem.util.exit_without("examples/approximate_index.py", "reduced")

enc = trajmem.encoders.FourierEncoder()
s = trajmem.synth.generate(20_000, seed=42)
mem = trajmem.TrajectoryMemory.build(s.future, enc, progress=False)
held = trajmem.synth.generate(200, seed=7)
q = trajmem.ConstantVelocityProducer(enc).produce(held)
k = 100
exact = mem.search(q, k)

mem.add_index("reduced", dim=32, alpha=3.0, directory=False)  # PCA projection (reduced extra)
for alpha in (1.0, 2.0, 3.0):  # per call: a larger shortlist, higher recall
    res = mem.search(q, k, index="reduced", params=trajmem.SearchParams(alpha=alpha))
    print(f"reduced, alpha {alpha}: recall@{k} = {trajmem.index.recall_at_k(res.ids, exact.ids):.4f}")

try:
    mem.add_index("faiss:IVF64,Flat", directory=False)  # the faiss extra
except trajmem.errors.ConfigError as exc:
    print("FAISS not installed:", exc)
else:
    for nprobe in (1, 4, 16):
        res = mem.search(q, k, index="faiss:IVF64,Flat", params=trajmem.IVFParams(nprobe=nprobe))
        rec = trajmem.index.recall_at_k(res.ids, exact.ids)
        print(f"faiss IVF64, nprobe {nprobe}: recall@{k} = {rec:.4f}")
# whatever the index, returned scores are canonical: where an id is found, its score is exact's
