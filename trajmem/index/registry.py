"""Index specs and the factory behind :meth:`TrajectoryMemory.add_index`.

========================  ================================================  =====================
spec                      index                                             build parameters
========================  ================================================  =====================
``"flat"``                exact scan of the memory's keys (built in)        —
``"reduced"``             PCA projection (:class:`ReducedIndex`)            ``dim``, ``alpha``,
                                                                            ``target_recall`` …
``"faiss:<factory>"``     any FAISS factory string (:class:`FaissIndex`)    ``alpha``
``"torch"``               float32 on a torch device (exact)                 ``device``
``"torch:bfloat16"``      centred bf16 keys, certified shortlist            ``device``, ``alpha``
``"torch:bfloat16-pca"``  bf16 coordinates in a principal basis             ``dim``, ``device``,
                                                                            ``alpha``
``"torch:reduced"``       a reduced index's projected keys on a device      ``device`` and the
                                                                            reduced parameters
========================  ================================================  =====================
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConfigError
from .base import Index

TORCH_SPECS = ("torch", "torch:bfloat16", "torch:bfloat16-pca", "torch:reduced")
SPECS = ("flat", "reduced", *TORCH_SPECS, "faiss:<factory string>")


def check_spec(spec: object) -> str:
    """``spec`` if it names an index kind (:data:`SPECS`), else a :class:`ConfigError`."""
    if isinstance(spec, str) and (spec in SPECS[:-1] or (spec.startswith("faiss:") and len(spec) > 6)):
        return spec
    raise ConfigError(f"unknown index {spec!r}: use one of {', '.join(repr(s) for s in SPECS)}")


def persists(spec: str) -> bool:
    """Whether indexes of ``spec`` are saved beside the memory's file (reduced and FAISS ones;
    torch indexes live on a device and are rebuilt)."""
    return spec == "reduced" or spec.startswith("faiss:")


def build_index(spec: str, keys: np.ndarray, params: dict[str, Any]) -> Index:
    """A new index of kind ``spec`` over unit float32 ``keys (N, d)`` with build ``params``
    (a parameter the kind does not take is refused by name)."""
    spec = check_spec(spec)
    taken = build_parameters(spec)
    bogus = sorted(set(params) - set(taken))
    if bogus:
        raise ConfigError(f"index {spec!r} takes no build parameter {bogus}; it takes {sorted(taken)}")
    if spec == "flat":
        raise ConfigError("'flat' is the built-in exact index; give the new index another name")
    if spec == "reduced":
        from .reduced import ReducedIndex

        return ReducedIndex.build(keys, **params)
    if spec.startswith("faiss:"):
        from .faiss_index import FaissIndex

        return FaissIndex.build(keys, spec[len("faiss:") :], **params)
    from . import torch_index as ti

    params = dict(params)
    if spec == "torch":
        return ti.TorchFlatIndex(keys, **params)
    if spec == "torch:bfloat16":
        return ti.TorchBF16Index(keys, **params)
    if spec == "torch:bfloat16-pca":
        return ti.TorchPCABF16Index(keys, **params)
    device = params.pop("device", "cpu")
    from .reduced import ReducedIndex

    return ti.TorchReducedIndex(ReducedIndex.build(keys, **params), device=device)


def build_parameters(spec: str) -> list[str]:
    """The keyword parameters an index of kind ``spec`` is built with."""
    import inspect

    spec = check_spec(spec)
    if spec == "flat":
        return []
    if spec in ("reduced", "torch:reduced"):
        from .reduced import ReducedIndex

        fn: Any = ReducedIndex.build
    elif spec.startswith("faiss:"):
        from .faiss_index import FaissIndex

        fn = FaissIndex.build
    else:
        from . import torch_index as ti

        fn = {"torch": ti.TorchFlatIndex, "torch:bfloat16": ti.TorchBF16Index}.get(spec, ti.TorchPCABF16Index)
    names = [
        p.name for p in inspect.signature(fn).parameters.values() if p.kind is inspect.Parameter.KEYWORD_ONLY
    ]
    return names + (["device"] if spec == "torch:reduced" else [])
