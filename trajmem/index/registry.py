"""Index specs and the factory behind :meth:`TrajectoryMemory.add_index`.

========================  ================================================  =====================
spec                      index                                             build parameters
========================  ================================================  =====================
``"flat"``                exact scan of the memory's keys (built in)        —
``"reduced"``             PCA projection (:class:`ReducedIndex`)            ``dim``, ``alpha``,
                                                                            ``target_recall`` …
``"faiss:<factory>"``     any FAISS factory string (:class:`FaissIndex`)    ``alpha``
``"torch"``               float32 on a torch device (exact)                 ``device``
``"torch:bfloat16"``      centred bf16 keys, certified shortlist            ``device``, ``alpha``,
                                                                            ``precision``
``"torch:bfloat16-pca"``  bf16 coordinates in a principal basis             ``dim``, ``device``,
                                                                            ``alpha``, ``precision``
``"torch:reduced"``       a reduced index's projected keys on a device      ``device`` and the
                                                                            reduced parameters
========================  ================================================  =====================
"""

from __future__ import annotations

from collections.abc import Callable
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


def _kind(spec: str) -> str:
    """The key of ``spec`` in :data:`BUILDERS`: ``"faiss"`` for every FAISS factory string."""
    return "faiss" if spec.startswith("faiss:") else spec


def _reduced() -> tuple[Any, Any, tuple[str, ...]]:
    from .reduced import ReducedIndex

    return (lambda keys, spec, **p: ReducedIndex.build(keys, **p)), ReducedIndex.build, ()


def _faiss() -> tuple[Any, Any, tuple[str, ...]]:
    from .faiss_index import FaissIndex

    return (lambda keys, spec, **p: FaissIndex.build(keys, spec[len("faiss:") :], **p)), FaissIndex.build, ()


def _torch(cls_name: str) -> Any:
    def entry() -> tuple[Any, Any, tuple[str, ...]]:
        from . import torch_index as ti

        cls = getattr(ti, cls_name)
        return (lambda keys, spec, **p: cls(keys, **p)), cls, ()

    return entry


def _torch_reduced() -> tuple[Any, Any, tuple[str, ...]]:
    from . import torch_index as ti
    from .reduced import ReducedIndex

    def build(keys: np.ndarray, spec: str, *, device: str = "cpu", **p: Any) -> Index:
        return ti.TorchReducedIndex(ReducedIndex.build(keys, **p), device=device)

    return build, ReducedIndex.build, ("device",)


#: one table, spec kind -> (builder(keys, spec, **params), the callable whose keyword-only
#: parameters are the build parameters, parameters beyond those); imports on use
BUILDERS: dict[str, Callable[[], tuple[Any, Any, tuple[str, ...]]]] = {
    "reduced": _reduced,
    "faiss": _faiss,
    "torch": _torch("TorchFlatIndex"),
    "torch:bfloat16": _torch("TorchBF16Index"),
    "torch:bfloat16-pca": _torch("TorchPCABF16Index"),
    "torch:reduced": _torch_reduced,
}


def build_index(spec: str, keys: np.ndarray, params: dict[str, Any]) -> Index:
    """A new index of kind ``spec`` over unit float32 ``keys (N, d)`` with build ``params``
    (a parameter the kind does not take is refused by name)."""
    spec = check_spec(spec)
    if spec == "flat":
        raise ConfigError("'flat' is the built-in exact index; give the new index another name")
    taken = build_parameters(spec)
    bogus = sorted(set(params) - set(taken))
    if bogus:
        raise ConfigError(f"index {spec!r} takes no build parameter {bogus}; it takes {sorted(taken)}")
    build, _, _ = BUILDERS[_kind(spec)]()
    return build(keys, spec, **params)


def build_parameters(spec: str) -> list[str]:
    """The keyword parameters an index of kind ``spec`` is built with."""
    import inspect

    spec = check_spec(spec)
    if spec == "flat":
        return []
    _, fn, extra = BUILDERS[_kind(spec)]()
    names = [
        p.name for p in inspect.signature(fn).parameters.values() if p.kind is inspect.Parameter.KEYWORD_ONLY
    ]
    return names + list(extra)
