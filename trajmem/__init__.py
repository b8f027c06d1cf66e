"""trajmem: trajectory memory for retrieval-based driving planners.

Encode recorded trajectories, keep them with their unit keys in a :class:`TrajectoryMemory`
(or a :class:`ShardedMemory` across machines), search it exactly (canonical, bit-reproducible
scores) or through an approximate index, and measure what the candidate sets reach.
Conventions (frames, shapes, keys, fingerprints, ordering, files): ``docs/conventions.md``.
"""

from . import data, encoders, index, kinematics, producers, stats, synth
from .errors import ExclusionWarning, TrajmemError
from .gating import Gate, Reranker, Selection, select
from .index import FlatParams, HNSWParams, IVFParams, KnnResult, SearchParams, knn
from .memory import TrajectoryMemory
from .producers import (
    ConstantTurnRateProducer,
    ConstantVelocityProducer,
    MedoidProducer,
    OracleProducer,
    RandomProducer,
)
from .query import Query, QueryProducer
from .result import Candidates, MemoryLike, PaddedResult, SearchResult
from .sharded import ShardedMemory, build_sharded
from .version import __version__

__all__ = [
    "TrajectoryMemory",
    "ShardedMemory",
    "build_sharded",
    "Query",
    "QueryProducer",
    "OracleProducer",
    "ConstantVelocityProducer",
    "ConstantTurnRateProducer",
    "MedoidProducer",
    "RandomProducer",
    "SearchResult",
    "MemoryLike",
    "Candidates",
    "PaddedResult",
    "SearchParams",
    "IVFParams",
    "FlatParams",
    "HNSWParams",
    "KnnResult",
    "TrajmemError",
    "ExclusionWarning",
    "select",
    "Selection",
    "Reranker",
    "Gate",
    "knn",
    "data",
    "encoders",
    "index",
    "kinematics",
    "producers",
    "stats",
    "synth",
    "__version__",
]
