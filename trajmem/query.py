"""Queries: latents in the space of one encoder, their fingerprint check and normalisation
(the query producers are in :mod:`trajmem.producers`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._validate import as_float_array, as_query_batch, check_finite
from .errors import ConfigError, FingerprintMismatchError, MissingFingerprintError, ShapeError


@dataclass(frozen=True, eq=False)
class Query:
    """Query latents ``(B, T, D)`` (or ``(T, D)`` for one) and the fingerprint of their encoder.

    Flattened keys ``(B, T·D)`` are accepted too. The memory normalises them as its schema
    says and refuses a query whose fingerprint is not its encoder's.
    """

    latents: np.ndarray
    fingerprint: str

    def __post_init__(self) -> None:
        if not isinstance(self.fingerprint, str) or not self.fingerprint:
            raise ConfigError(f"Query.fingerprint must be a non-empty string, got {self.fingerprint!r}")
        arr = as_float_array(self.latents, "query latents", None)  # float64 stays float64
        if arr.ndim not in (1, 2, 3):
            raise ShapeError(f"query latents must be (B, T, D), (T, D) or (B, T·D); got {arr.shape}")
        check_finite(arr, "query latents")
        arr.setflags(write=False)
        object.__setattr__(self, "latents", arr)

    def __len__(self) -> int:
        return 1 if self.latents.ndim == 1 else len(self.latents)

    def __repr__(self) -> str:
        shape = "x".join(str(d) for d in self.latents.shape)
        return (
            f"Query({len(self)} queries, latents {shape} {self.latents.dtype}, "
            f"fingerprint {self.fingerprint[:12]}…)"
        )


def query_keys(
    query: Query | object,
    *,
    memory_fingerprint: str,
    latent_shape: tuple[int, int],
    normalization: str,
    fingerprint: str | None = None,
    unchecked: bool = False,
) -> np.ndarray:
    """Unit float32 keys ``(B, T·D)`` of a query for a memory of ``memory_fingerprint``: the
    fingerprint check (a :class:`Query` carries it; a bare array needs ``fingerprint=`` or
    ``unchecked=True``), the shared batch checks (:func:`trajmem._validate.as_query_batch`)
    and the memory's normalisation. Every memory-like search goes through here."""
    from .keys import normalize

    if isinstance(query, Query):
        if fingerprint is not None and fingerprint != query.fingerprint:
            raise FingerprintMismatchError(
                f"fingerprint= {fingerprint!r} contradicts the Query's own {query.fingerprint!r}"
            )
        fp: str | None = query.fingerprint
        lat = query.latents
    else:
        if fingerprint is None and not unchecked:
            raise MissingFingerprintError(
                "a bare array query needs fingerprint=<the encoder's fingerprint> (or "
                "unchecked=True to skip the check); pass a trajmem.Query to carry it"
            )
        fp = fingerprint
        lat = query  # type: ignore[assignment]  # checked by as_query_batch below
    if fp is not None and fp != memory_fingerprint:
        raise FingerprintMismatchError(
            f"the query was made by encoder {fp} but the memory was built by "
            f"{memory_fingerprint}; re-encode the query (or rebuild the memory) with one encoder"
        )
    t, d = latent_shape
    batch = as_query_batch(lat, t * d, latent_shape=(t, d))
    return normalize(batch, normalization, (t, d), name="query")


@runtime_checkable
class QueryProducer(Protocol):
    """Anything that turns a batch of scene inputs into a :class:`Query` (e.g. an intent
    predictor, or the baselines of :mod:`trajmem.producers`)."""

    def produce(self, batch: Any) -> Query: ...
