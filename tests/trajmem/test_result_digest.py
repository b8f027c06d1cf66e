"""Results do not move when the internals do: one digest over keys and search results (exact,
with exclusions, through the reduced index, single and batch queries) of a memory built in one
go and grown by two appends. The expected value was computed at commit 769263c, before the
streaming changes (normalize without copies, appends into reserved room, the blocked reduced
scan); a change of it means a change of results, which needs a reason in the changelog."""

import hashlib

import numpy as np
import pytest

import trajmem

EXPECTED = "263259ddaf2bae2aceb8e9eb52210b43ab15353ed34a9ffe7ed2f5c6ee224380"


def test_the_digest_of_keys_and_results_is_unchanged():
    pytest.importorskip("sklearn")
    s = trajmem.synth.generate(3000, seed=42)
    enc = trajmem.encoders.FourierEncoder()
    mem = trajmem.TrajectoryMemory.build(s.future[:2000], enc, metadata={"log": s.log[:2000]}, progress=False)
    mem.add(s.future[2000:2600], enc, metadata={"log": s.log[2000:2600]}, progress=False)
    mem.add(s.future[2600:], enc, metadata={"log": s.log[2600:]}, progress=False)
    q = trajmem.OracleProducer(enc).produce(s.windows().subset(np.arange(0, 3000, 37)))
    outs = [mem.search(q, 50), mem.search(q, 50, exclude={"log": s.log[::37]})]
    mem.add_index("reduced", dim=32, alpha=4.0)
    outs.append(mem.search(q, 50, index="reduced"))
    outs.append(mem.search(trajmem.Query(q.latents[:1], q.fingerprint), 10, index="reduced"))
    h = hashlib.sha256()
    for r in outs:
        h.update(np.ascontiguousarray(r.ids).tobytes())
        h.update(np.ascontiguousarray(r.scores).tobytes())
    h.update(np.ascontiguousarray(mem.keys).tobytes())
    assert h.hexdigest() == EXPECTED
