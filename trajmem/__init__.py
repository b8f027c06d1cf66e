"""trajmem: trajectory memory for retrieval-based driving planners.

Encode recorded trajectories, keep them with their unit keys in a :class:`TrajectoryMemory`,
search it exactly (canonical, bit-reproducible scores) and measure the candidate sets.
"""

from . import data, encoders, eval, index, kinematics, stats, synth
from .errors import TrajmemError
from .index.flat import knn
from .memory import TrajectoryMemory
from .query import Query, QueryProducer
from .result import Candidates, SearchResult
from .select import Gate, Reranker, Selection, select

try:  # one version number: the installed distribution's (pyproject.toml)
    from importlib.metadata import PackageNotFoundError, version

    __version__ = version("trajmem")
except PackageNotFoundError:  # pragma: no cover - running from a source tree never installed
    __version__ = "0.1.0"

__all__ = [
    "TrajectoryMemory",
    "Query",
    "QueryProducer",
    "SearchResult",
    "Candidates",
    "TrajmemError",
    "select",
    "Selection",
    "Reranker",
    "Gate",
    "knn",
    "data",
    "encoders",
    "eval",
    "index",
    "kinematics",
    "stats",
    "synth",
    "__version__",
]
