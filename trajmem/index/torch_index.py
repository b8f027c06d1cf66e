"""The torch backend of the exact and reduced indexes (the ``torch`` extra).

Keys live as a torch tensor on a chosen device (``cpu``, ``cuda``). One class per algorithm,
each an :class:`~trajmem.index.base.Index` behind ``TrajectoryMemory.search`` (which also takes
torch tensor queries and answers with tensors, :meth:`~trajmem.result.SearchResult.to_torch`);
each finds shortlists, then the memory's canonical float64 re-score of docs/conventions.md:

- :class:`TorchFlatIndex` (``"torch"``): exact, as the flat index: every row within
  :func:`shortlist_slack` of the K-th float32 score is kept, so results are bit-identical.
- :class:`TorchBF16Index` (``"torch:bfloat16"``, opt-in): centred keys ``k − μ`` in bf16 (the
  term ``q·μ`` is the same for every row and is dropped), so the rounding error scales with ``‖k
  − μ‖`` instead of ``‖k‖``. bf16 matmuls round their output to bf16 too (8 significant bits);
  to keep that error small where it matters, each query carries one extra column ``−c_q``
  against a column of ones in the keys, with ``c_q`` an estimate of its K-th centred score from
  a seeded sample of rows, so the products near the K-th score come out near zero, where bf16 is
  fine-grained. Every row whose bf16 score can still tie or beat the true K-th score, given a
  bound on the bf16 error (:func:`_kept`), goes to the re-score, and the ``ceil(α·K)`` best rows
  in any case (α = 1 by default): so the re-score sees the true top-K, and the result is exact,
  whenever each score's error is within its bound (a 6σ bound of the keys' and the query's
  rounding to bf16, :func:`float32_error_bound` for AMX's float32 sums, and the output's own
  rounding to bf16 in full). Where scores are denser than bf16 resolves (standstill queries
  among thousands of near-standstill rows) the shortlist grows instead of losing rows. The K
  best by bf16 are passed on as ``likely`` (:class:`~trajmem.index.base.Shortlists`): the
  re-score takes them to float64 at once and sends only the rest through its float32 prefilter.
- :class:`TorchPCABF16Index` (``"torch:bfloat16-pca"``, ``dim=r``): the same stage on the bf16
  coordinates ``Vᵀ(k − μ)`` in an orthonormal basis ``V (d, r)`` of the mean and the leading
  principal directions (randomly rotated, :func:`_pca_basis`); each row's residual norm ``ρ``
  joins its error bound as ``‖q − VVᵀq‖·ρ``, so the shortlist still holds the true top-K, from a
  scan ``d/r`` times smaller.
- :class:`TorchReducedIndex` (``"torch:reduced"``): the projected keys of a
  :class:`~trajmem.index.reduced.ReducedIndex` as a tensor (float32).

Shortlists return to the host (row numbers only) and the re-score runs the canonical code of
:mod:`~trajmem.index.canonical` on the memory's float32 keys, so ids and scores are
bit-identical to the numpy backends.
"""

from __future__ import annotations

import warnings
from collections import Counter
from typing import Any

import numpy as np

from ..errors import ConfigError, InvalidKError
from ..torch_runtime import resolve_device
from .base import Capabilities, SearchParams, Shortlists
from .cpu import features as cpu_features
from .filters import RowFilter
from .rounding import float32_error_bound, float64_error_bound, shortlist_slack

__all__ = ["TorchFlatIndex", "TorchBF16Index", "TorchPCABF16Index", "TorchReducedIndex"]

_PAD = 32  # bf16 keys get 32 extra columns (the offset column, then zeros): AMX tiles stay whole
_SAMPLE = 4096


def _torch():
    try:
        import torch
    except ImportError:
        raise ConfigError("the torch backend needs the 'torch' extra: pip install trajmem[torch]") from None
    return torch


def _as_alpha(alpha: object) -> float | None:
    if alpha is not None and not (
        isinstance(alpha, (int, float)) and not isinstance(alpha, bool) and alpha >= 1
    ):
        raise ConfigError(f"alpha must be a number >= 1, got {alpha!r}")
    return None if alpha is None else float(alpha)


class PerformanceWarning(UserWarning):
    """An index that runs on a slow path on this machine (e.g. bf16 without bf16 instructions)."""


class _TorchIndex:
    """What the torch indexes share: the device, the :class:`Index` protocol (numpy row
    numbers in and out) and the per-call ``alpha``. Subclasses score a block of queries."""

    params_type: type[SearchParams] | None = SearchParams
    name = "torch"
    alpha = 2.0

    def __init__(self, n: int, d: int, device: object) -> None:
        self.torch = _torch()
        self.device = resolve_device(device)
        self.n, self.d = n, d

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.name!r}: {self.n:,} keys of {self.d:,} dims on "
            f"{self.device}, alpha {self.alpha:g})"
        )

    #: certified exact (float32, or bf16 with per-score error bounds), or approximate
    exact = False

    #: what the scan computes in (the bf16 indexes choose per device)
    precision = "float32"

    @property
    def capabilities(self) -> Capabilities:
        native = self.precision == "float32" or getattr(self, "bf16", "native") != "emulated"
        return Capabilities(
            exact=self.exact, persists=False, device=str(self.device), precision=self.precision, native=native
        )

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        torch = self.torch
        alpha = self.alpha if params is None or params.alpha is None else float(params.alpha)
        q = torch.as_tensor(np.ascontiguousarray(queries32), device=self.device)
        step = max(1, min(256, (1 << 28) // (4 * max(self.n, 1))))
        out = Shortlists()
        hints: list[np.ndarray] = []
        for s in range(0, len(q), step):
            for rows, hint in self._block(q[s : s + step], k, alpha, row_filter, s):
                out.append(rows.cpu().numpy().astype(np.int64, copy=False))
                if hint is not None:
                    hints.append(hint.cpu().numpy())
        if hints and len(hints) == len(out):
            out.likely = hints
        return out

    def _block(self, qq, k: int, alpha: float, row_filter: RowFilter | None, s: int) -> list:
        """Per query of the block ``qq (b, d)`` (queries ``s..`` of the batch): its shortlist
        (a 1-D int64 tensor) and a hint (bool tensor or ``None``)."""
        raise NotImplementedError

    def _filtered(self, scores, k: int, row_filter: RowFilter | None, s: int):
        if row_filter is None:
            return scores
        scores = scores.float() if scores.dtype != self.torch.float32 else scores
        row_filter.apply(scores, 0, s)
        finite = self.torch.isfinite(scores).sum(1)
        if (finite < k).any():
            raise InvalidKError(f"k={k} exceeds the rows left after exclusions ({int(finite.min())})")
        return scores

    def _keys_tensor(self, keys: np.ndarray):
        """float32 keys on the device: on the CPU a zero-copy view of the memory's keys."""
        with warnings.catch_warnings():  # the keys are read-only; torch is never asked to write
            warnings.simplefilter("ignore", UserWarning)
            if self.device.type == "cpu":
                return self.torch.from_numpy(np.asarray(keys))
            return self.torch.as_tensor(np.asarray(keys), device=self.device)


class TorchFlatIndex(_TorchIndex):
    """Exact: float32 keys ``(N, d)`` on ``device``; every row within :func:`shortlist_slack`
    of the K-th float32 score is kept, so results are bit-identical to the flat index. On the
    CPU the keys are the memory's own (zero-copy) and the scan is the flat index's blocked one:
    one ``(B, N)`` product and a top-k over it were 1.8× slower than ``faiss.knn`` at 1 M ×
    2,048, batch 64 (AVX2); the tensor product serves other devices."""

    name = "torch"
    params_type = None
    exact = True

    def __init__(self, keys: np.ndarray, *, device: str = "cpu") -> None:
        super().__init__(keys.shape[0], keys.shape[1], device)
        self.keys = self._keys_tensor(keys)

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        if params is not None:
            raise ConfigError(f"the exact torch index takes no search parameters, got {params!r}")
        if self.device.type == "cpu":  # the same keys (zero-copy): the flat index's blocked scan
            from .flat import flat_shortlists

            return Shortlists(flat_shortlists(self.keys.numpy(), queries32, k, row_filter=row_filter))
        return super().shortlists(queries32, k, row_filter=row_filter)

    def _block(self, qq, k, alpha, row_filter, s):
        torch = self.torch
        scores = self._filtered(qq @ self.keys.T, k, row_filter, s)
        kth = torch.topk(scores, k, dim=1, sorted=False).values.min(1).values
        keep = scores >= (kth - np.float32(shortlist_slack(self.d)))[:, None]
        return [(torch.nonzero(row)[:, 0], None) for row in keep]

    @property
    def nbytes(self) -> int:
        """Bytes of the scan structure: the float32 keys themselves."""
        return int(self.keys.numel() * 4)


class TorchReducedIndex(_TorchIndex):
    """A :class:`~trajmem.index.reduced.ReducedIndex`'s projected keys as a float32 tensor on
    ``device``: the ``ceil(α·K)`` best rows by projection (α the reduced index's own)."""

    name = "torch:reduced"

    def __init__(self, reduced: Any, *, device: str = "cpu") -> None:
        super().__init__(len(reduced.z), reduced.components.shape[1], device)
        self.reduced = reduced
        self.alpha = float(reduced.alpha)
        self.components = self.torch.as_tensor(reduced.components, device=self.device)
        self.scan = self.torch.as_tensor(reduced.z, device=self.device)

    def _block(self, qq, k, alpha, row_filter, s):
        torch = self.torch
        scores = self._filtered((qq @ self.components.T) @ self.scan.T, k, row_filter, s)
        m = int(min(self.n, np.ceil(alpha * k)))
        top = torch.topk(scores, m, dim=1, sorted=False)
        return [(r[torch.isfinite(v)], None) for r, v in zip(top.indices, top.values)]

    @property
    def nbytes(self) -> int:
        return int(self.scan.numel() * self.scan.element_size() + self.components.numel() * 4)


class TorchBF16Index(_TorchIndex):
    """Centred bf16 keys ``k − μ`` on ``device`` and a certified shortlist (module docstring):
    exact whenever each score's error is within its bound. ``alpha`` (default 1): the
    ``ceil(α·K)`` best rows by bf16 are kept in any case. ``precision="auto"`` on a CPU that
    would emulate bf16 scans in float32, and over all dimensions that is the flat index's scan
    of the memory's own keys (no copy; a centred float32 copy and one ``(B, N)`` product were
    1.8× slower than ``faiss.knn`` at 1 M × 2,048, batch 64, AVX2)."""

    name = "torch:bfloat16"
    _dim: int | None = None
    exact = True  # the certified shortlist holds the true top-K

    def __init__(
        self,
        keys: np.ndarray,
        *,
        device: str = "cpu",
        alpha: float | None = None,
        seed: int = 42,
        precision: str = "auto",
    ) -> None:
        super().__init__(keys.shape[0], keys.shape[1], device)
        a = _as_alpha(alpha)
        self.alpha = 1.0 if a is None else a
        self.bf16 = "cuda" if self.device.type == "cuda" else str(cpu_features()["bf16"])
        self.precision = _scan_precision(precision, self.bf16, self.name)
        self._dtype = getattr(self.torch, self.precision)
        self._unit, self._rel = _UNIT[self.precision], _REL[self.precision]
        # the memory's own keys, for the flat index's scan of them on the CPU: over all
        # dimensions in float32 for every call (the same exactly, without a centred float32 copy,
        # N·(d+32)·4 bytes); with a projection for the batches whose shortlists would re-score
        # as many rows as the memory holds (a loose residual bound), where one scan reads less
        # (1 M × 2,048 structured keys, dim 256, batch 64: 0.59× faiss.knn)
        scans_keys = self.device.type == "cpu" and (self._dim is not None or self.precision == "float32")
        self._keys = np.asarray(keys) if scans_keys else None
        self.paths: Counter[str] = Counter()  # how many calls took each path
        if not self._flat_only:
            self._build_bf16(keys, self._dim, seed)

    @property
    def _flat_only(self) -> bool:
        """Every call is the flat scan of the memory's keys (no bf16 structure is built)."""
        return self._keys is not None and self._dim is None

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        params: SearchParams | None = None,
    ) -> Shortlists:
        keys = self._keys
        flat = keys is not None and (
            self._flat_only  # or a batch whose shortlists would re-score more rows than a scan reads
            or (len(queries32) > 1 and self._expected_rows(np.ascontiguousarray(queries32), k) >= self.n)
        )
        if keys is None or not flat:
            self.paths["projected"] += 1
            return super().shortlists(queries32, k, row_filter=row_filter, params=params)
        from .flat import flat_shortlists

        _as_alpha(None if params is None else params.alpha)  # a bad alpha is still refused
        self.paths["flat"] += 1
        return Shortlists(flat_shortlists(keys, queries32, k, row_filter=row_filter))

    def _expected_rows(self, qq, k: int) -> float:
        """The rows the certified shortlists of the queries ``qq (b, d)`` (an array or a tensor)
        would hold in all, estimated on the seeded sample from the bound's dominant term, the
        projection's residual ``‖q − VVᵀq‖·ρ`` (rows whose upper bound reaches the sample's K-th
        lower bound, scaled to N)."""
        torch = self.torch
        q64 = torch.as_tensor(qq, device=self.device).double()
        proj = q64 @ self.basis
        rq = _residual_norm(q64, proj).float()
        est = proj.float() @ self._sample_scan[:, : self._width].float().T  # (b, S)
        err = rq[:, None] * self._sample_resid[None, :]
        n_s = est.shape[1]
        kth = int(min(n_s, max(1, np.ceil(k * n_s / self.n))))
        kth_lo = torch.topk(est - err, kth, dim=1).values[:, -1:]
        return float(((est + err) >= kth_lo).float().mean(1).sum()) * self.n

    def __repr__(self) -> str:
        how = ""
        if self._flat_only:
            how = " (the flat index's, of the memory's keys)"
        elif self._keys is not None:
            how = "; the flat scan of the memory's keys for batches whose shortlists would hold N rows"
        return super().__repr__()[:-1] + f", scan {self.precision}{how}, bf16 {self.bf16})"

    def _build_bf16(self, keys: np.ndarray, dim: int | None, seed: int) -> None:
        """The bf16 scan: centred keys ``k − μ`` ``(N, d)``, or with ``dim`` their coordinates
        ``z = Vᵀ(k − μ)`` ``(N, dim)`` in an orthonormal basis ``V`` of the keys' leading
        principal directions, with each row's residual norm ‖(k − μ) − Vz‖ (float64 sums) for
        the certificate; plus a column of ones for the offset, padding, norms and a sample."""
        torch = self.torch
        mean = np.asarray(keys, np.float64).mean(0) if self.n <= 16384 else _chunked_mean(keys)
        self.mean = torch.as_tensor(mean.astype(np.float32), device=self.device)
        self.basis: Any = None
        self._resid: Any = None
        if dim is not None:
            self.basis = torch.as_tensor(_pca_basis(keys, mean, int(dim), seed), device=self.device)
        width = self.d if dim is None else int(dim)
        self._width = width
        scan = torch.zeros((self.n, width + _PAD), dtype=self._dtype, device=self.device)
        var = torch.zeros(width, dtype=torch.float64, device=self.device)
        norms = torch.empty(self.n, dtype=torch.float32, device=self.device)
        resid: Any = (
            None if self.basis is None else torch.empty(self.n, dtype=torch.float64, device=self.device)
        )
        mean64 = torch.as_tensor(mean, device=self.device)
        for s in range(0, self.n, 4096):
            blk = torch.as_tensor(np.asarray(keys[s : s + 4096]), device=self.device)
            if self.basis is None:
                var += ((blk.double() - mean64) ** 2).sum(0)
                b16 = (blk - self.mean).to(self._dtype)
            else:
                c = blk.double() - mean64
                z = c @ self.basis
                var += (z * z).sum(0)
                resid[s : s + len(z)] = _residual_norm(c, z)
                b16 = z.to(self._dtype)
            scan[s : s + len(b16), :width] = b16
            norms[s : s + len(b16)] = torch.linalg.vector_norm(b16.float(), dim=1)
        scan[:, width] = 1.0
        self.scan = scan
        # norms of the stored rows: they bound each row's error from AMX's float32 sums
        self._norms = norms * (1 + width * 2.0**-24)  # room for the float32 sums of squares
        if resid is not None:
            self._resid = (resid * (1 + 1e-6)).float() * (1 + 2.0**-23)  # rounded up to float32
        self._var = (var / self.n).float()
        rng = np.random.default_rng(seed)
        sample = torch.as_tensor(np.sort(rng.choice(self.n, size=min(_SAMPLE, self.n), replace=False)))
        self._sample_scan = scan[sample.to(self.device)].contiguous()  # for the offset estimate
        self._sample_resid: Any = None if resid is None else self._resid[sample.to(self.device)]

    def _block(self, qq, k, alpha, row_filter, s):
        torch = self.torch
        m = int(min(self.n, np.ceil(alpha * k)))
        scores, cutoff, err = self._bf16_scores(qq, k, m)
        if row_filter is None:
            return list(_top_above(scores, cutoff, m, err, (self._norms, self._resid), k, self._rel))
        # with exclusions: the same certificate over whole rows
        scores = self._filtered(scores, k, row_filter, s)
        e = _row_err(err, self._norms, self._resid)
        keep = _kept(scores, e, k, m, self._rel)[0] & torch.isfinite(scores)
        return [(torch.nonzero(row)[:, 0], None) for row in keep]

    def _bf16_scores(self, qq, k: int, m: int):
        """bf16 scores ``(b, N)`` offset by each query's estimated K-th centred score, a cutoff
        ``(b,)`` above which about 4·m rows are expected (from the same sample), and per query
        the bound on a score's error before its rounding to bf16 as ``(base, slope, resid)``
        (each ``(b,)``; ``resid`` ``None`` without a projection): ``base + slope·‖row‖ +
        resid·ρ`` for a stored row of norm ``‖row‖`` and residual norm ``ρ`` (:func:`_kept`).
        It covers the keys' and the query's rounding to bf16 (:meth:`_margin`), AMX's float32
        sums, the float32 ``k − μ`` behind unprojected keys, and with a projection ``V`` the
        part of the score it leaves out: ``|q·(k − μ − Vz)| <= ‖q − VVᵀq‖·ρ`` (Cauchy–Schwarz;
        both residuals are orthogonal to ``V``)."""
        torch = self.torch
        w = self._width
        resid = None
        if self.basis is None:
            proj = qq
        else:  # float64, so that the projection's own error is ~1e-13, not float32's ~1e-5
            q64 = qq.double()
            proj = q64 @ self.basis
            resid = (_residual_norm(q64, proj) * (1 + 1e-6)).float() * (1 + 2.0**-23)
        qb = torch.zeros((len(qq), w + _PAD), dtype=self._dtype, device=self.device)
        qb[:, :w] = proj.to(self._dtype)
        est = (qb @ self._sample_scan.T).float()  # (b, S): centred scores of a seeded sample
        n_s = est.shape[1]

        def rank(x: int) -> int:
            return int(min(n_s - 1, max(0, np.ceil(x * n_s / self.n) - 1)))

        srt = torch.topk(est, rank(4 * m) + 1, dim=1).values
        c = srt[:, rank(k)]
        c_b = c.to(self._dtype)
        qb[:, w] = -c_b
        # one query: a matrix-vector product (a one-column matmul is ~2.5x slower); small batches:
        # (N, d) @ (d, b) (its transpose used as a view) beats (b, d) @ (d, N) until ~128
        # queries (measurements: docs/design/rescore.md)
        if len(qq) == 1:
            scores = torch.mv(self.scan, qb[0])[None]
        else:
            scores = (self.scan @ qb.T).T if len(qq) < 128 else qb @ self.scan.T
        # Σ|products| <= ‖stored row‖·‖query‖ + |offset|; each float32 rounding is relative to it
        rel = (float32_error_bound(w + 1) + 2.0**-24) * (1 + 1e-6)
        slope = rel * torch.linalg.vector_norm(qb[:, :w].float(), dim=1)
        base = self._margin(proj) + rel * c_b.float().abs()
        if resid is not None:  # the float64 projections of query and keys (‖k − μ‖ <= 2)
            qnorm = torch.linalg.vector_norm(qq.float(), dim=1)
            base = base + 4 * np.sqrt(w) * float64_error_bound(self.d) * qnorm
        return scores, (srt[:, -1] - c_b.float()) - 1e-3, (base, slope, resid)

    def _margin(self, qq):
        """Per query ``qq (b, w)`` (the query, or its projection), 6σ of the bf16 rounding error
        of a centred score under the independent rounding model: keys and query both rounded
        to 8 significant bits (u = 2⁻⁸), error variance u²/3 · Σ qᵢ² E[cᵢ²] for each, cᵢ the
        stored coordinates (a failure probability of ~2e-9 per score under that model)."""
        torch = self.torch
        u = self._unit
        return 6.0 * u * np.sqrt(2.0 / 3.0) * torch.sqrt((qq.float() ** 2) @ self._var)

    @property
    def nbytes(self) -> int:
        """Bytes of the scan structure: bf16 rows and sample rows, norms (and with a basis, the
        basis and the residual norms); 0 where it scans the memory's own keys."""
        if self._flat_only:
            return 0
        extra = 0 if self.basis is None else self.basis.numel() * 8 + self._resid.numel() * 4
        size = self.scan.element_size()
        return int((self.scan.numel() + self._sample_scan.numel()) * size + self._norms.numel() * 4 + extra)


class TorchPCABF16Index(TorchBF16Index):
    """:class:`TorchBF16Index` on the bf16 coordinates ``Vᵀ(k − μ)`` in an orthonormal basis
    ``V (d, dim)`` of the mean and the leading principal directions; each row's residual norm
    joins its error bound, so the shortlist still holds the true top-K (module docstring)."""

    name = "torch:bfloat16-pca"

    def __init__(
        self,
        keys: np.ndarray,
        *,
        dim: int,
        device: str = "cpu",
        alpha: float | None = None,
        seed: int = 42,
        precision: str = "auto",
    ) -> None:
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or not 1 <= dim < keys.shape[1]:
            raise ConfigError(f"dim must be an integer in 1..{keys.shape[1] - 1}, got {dim!r}")
        self._dim = int(dim)
        super().__init__(keys, device=device, alpha=alpha, seed=seed, precision=precision)
        self.name = f"torch:bfloat16-pca-{self._dim}"


#: bf16's unit roundoff (8 significant bits), with room for the division in |x| <= |v|/(1 − u)
_BF16_REL = 2.0**-8 * (1 + 2.0**-7)
#: per scan precision: the unit roundoff of a stored coordinate, and the relative bound on the
#: rounding of a matmul's output (bf16 rounds its outputs to 8 bits; float32 to 24)
_UNIT = {"bfloat16": 2.0**-8, "float32": 2.0**-24}
_REL = {"bfloat16": _BF16_REL, "float32": 2.0**-24 * (1 + 2.0**-23)}
SCAN_PRECISIONS = ("auto", "bfloat16", "float32")


def _scan_precision(precision: object, bf16: str, name: str) -> str:
    """The scan's precision for ``precision`` (``"auto"``: bfloat16 where the device computes
    in it natively — a GPU, or a CPU with AMX or AVX-512 BF16 — float32 elsewhere, where torch
    would emulate bf16 several times slower than float32); asking for bfloat16 where it is
    emulated warns (:class:`PerformanceWarning`)."""
    if precision not in SCAN_PRECISIONS:
        raise ConfigError(f"precision must be one of {SCAN_PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return "float32" if bf16 == "emulated" else "bfloat16"
    if precision == "bfloat16" and bf16 == "emulated":
        warnings.warn(
            f"{name!r} with precision='bfloat16' on a CPU without bf16 instructions (no AMX, no AVX-512 "
            "BF16): torch emulates bf16 here, several times slower than float32; precision='auto' "
            "scans in float32 on this machine",
            PerformanceWarning,
            stacklevel=4,
        )
    return str(precision)


def _kept(vals, err, k: int, m: int, a: float = _BF16_REL):
    """Which of the bf16 scores ``vals (..., n)`` (float; ``-inf`` for rows excluded) can still
    tie or beat the true K-th score, the ``m`` best (m = ⌈α·K⌉ ≥ K) kept in any case: a bool
    mask of the same shape, and the lower bound on the true K-th score ``(..., 1)``. ``err``
    (broadcast to ``vals``) bounds each score's error before its output was rounded to bf16.

    A score ``s`` comes out of the matmul as ``v`` with ``|v − s| <= err + a·|v|`` (a: bf16's
    rounding of the output, relative), so ``lo <= s <= hi`` for ``lo, hi = v ∓ (err + a·|v|)``.
    The true K-th score is at least the K-th largest ``lo``; a row whose ``hi`` stays below that
    cannot reach it. Over a subset of the rows that holds the K best, the K-th largest ``lo`` is
    lower still: the subset keeps every row the whole would."""
    torch = _torch()
    pos = vals >= 0
    hi = torch.where(pos, vals * (1 + a), vals * (1 - a)) + err
    lo = torch.where(pos, vals * (1 - a), vals * (1 + a)) - err
    kth_lo = torch.topk(lo, k, dim=-1).values[..., -1:]
    keep = hi >= kth_lo
    if m > k:  # the K best are kept already (lo grows with v: the K-th v is at least kth_lo)
        keep |= vals >= torch.topk(vals, m, dim=-1).values[..., -1:]
    return keep, kth_lo


def _row_err(err, norms, resid, i: int | None = None, idx=None):
    """The error bound of :meth:`TorchBF16Index._bf16_scores` per (query, row): ``(b, N)`` for all
    queries and rows, or ``(len(idx),)`` for query ``i`` and rows ``idx``."""
    base, slope, rq = err
    if i is None:
        e = base[:, None] + slope[:, None] * norms[None, :]
        return e if rq is None else e + rq[:, None] * resid[None, :]
    n = norms if idx is None else norms[idx]
    e = base[i] + slope[i] * n
    return e if rq is None else e + rq[i] * (resid if idx is None else resid[idx])


def _top_above(scores, cutoff, m: int, err, rownorms, k: int, a: float = _BF16_REL) -> list:
    """Per row, every entry of ``scores (b, N)`` that :func:`_kept` keeps, from the error bound
    of :func:`_row_err` (``err = (base, slope, resid)`` per query, ``rownorms = (norms (N,),
    residuals (N,) or None)``): all go to the re-score, with a mask of the ``k`` best among
    them (all false where more than ``4·m`` candidates came). Only entries above ``cutoff
    (b,)`` are examined where at least ``m`` lie above it and no entry below it can be kept."""
    torch = _torch()
    norms, resid = rownorms
    low = cutoff.to(scores.dtype)
    low = torch.where(low.float() > cutoff, torch.nextafter(low, torch.full_like(low, -1.0)), low)
    hit, bounds = _hits(scores >= low[:, None])  # low <= cutoff: never fewer rows than the cutoff keeps
    base, slope, rq = err
    # the largest hi of an entry below low (hi grows with v, and every row's norm <= the largest)
    lowf = low.float()
    below = lowf + a * lowf.abs() + base + slope * float(norms.max())
    if rq is not None:
        below = below + rq * float(resid.max())
    below = below.tolist()
    wide: dict[int, float] = {}  # query -> the lowest score whose row can still be kept
    found: dict[int, tuple] = {}
    for i in range(len(scores)):
        idx = hit[bounds[i] : bounds[i + 1]]
        if len(idx) < m:  # too few above the cutoff to bound the K-th score: the whole row
            wide[i] = -float("inf")
            continue
        vals = scores[i, idx].float()
        keep, kth_lo = _kept(vals, _row_err(err, norms, resid, i, idx), k, m, a)
        if below[i] >= float(kth_lo):  # rows below the cutoff can still be kept: widen to the
            # lowest score whose largest possible hi (the largest row error) reaches kth_lo
            top = float(kth_lo) - (below[i] - lowf[i].item() - a * abs(lowf[i].item()))
            t = top / (1 + a) if top >= 0 else top / (1 - a)
            wide[i] = min(t - abs(t) * 1e-6 - 1e-30, lowf[i].item())  # room for float32's rounding of t
        else:
            found[i] = (idx[keep], vals[keep])
    if wide:  # one more pass over the rows of those queries only, from each one's own threshold
        thr = torch.full((len(scores),), float("inf"), dtype=torch.float32, device=scores.device)
        thr[list(wide)] = torch.tensor(list(wide.values()), dtype=torch.float32, device=scores.device)
        hit2, b2 = _hits(scores >= thr[:, None])  # no gather of the rows: a strided view is slow
        for i in wide:
            idx = hit2[b2[i] : b2[i + 1]]
            vals = scores[i, idx].float()
            keep, _ = _kept(vals, _row_err(err, norms, resid, i, idx), k, m, a)
            found[i] = (idx[keep], vals[keep])
    out = []
    for i in range(len(scores)):
        idx, vals = found[i]
        hint = torch.zeros(len(idx), dtype=torch.bool, device=scores.device)
        if len(idx) <= 4 * m:  # where bf16 cannot order the candidates its K best say nothing
            hint[torch.topk(vals, min(k, len(vals)), sorted=False).indices] = True
        out.append((idx, hint))
    return out


def _hits(mask) -> tuple:
    """The columns of the true entries of ``mask (b, N)``, row after row, as one int64 tensor,
    and the bounds of each row's part (a list of ``b + 1``). On the CPU through numpy's
    ``flatnonzero``, ~10× faster than ``torch.nonzero`` on a matrix of millions of entries."""
    torch = _torch()
    b, n = mask.shape
    if mask.device.type == "cpu":
        flat = np.flatnonzero(mask.contiguous().numpy())
        bounds = np.searchsorted(flat, np.arange(b + 1, dtype=np.int64) * n).tolist()
        return torch.from_numpy(flat % n), bounds
    hit = torch.nonzero(mask)
    bounds = torch.searchsorted(hit[:, 0].contiguous(), torch.arange(b + 1, device=mask.device))
    return hit[:, 1], bounds.tolist()


def _residual_norm(x, z):
    """``‖x − Vz‖`` per row from ``x (n, d)`` and its coordinates ``z = Vᵀx (n, w)`` (float64,
    ``V`` orthonormal): ``√(‖x‖² − ‖z‖²)``, with room for the float64 sums (γ_d of each) and for
    ``V`` being orthonormal only to float64's precision, so never below the true value."""
    xx, zz = (x * x).sum(1), (z * z).sum(1)
    slack = 2 * float64_error_bound(x.shape[1]) * (xx + zz) + 1e-14
    return ((xx - zz).clamp_min(0) + slack).sqrt()


def _pca_basis(keys: np.ndarray, mean: np.ndarray, dim: int, seed: int) -> np.ndarray:
    """An orthonormal basis ``(d, dim)`` float64 of a subspace holding the keys' mean and their
    leading ``dim − 1`` principal directions (randomised SVD of a seeded sample of centred
    rows, ``torch.pca_lowrank``), in random (seeded) axes.

    Any orthonormal basis keeps the certificate sound; this one keeps it tight. The mean's
    direction: queries are not centred, so without it every query would carry ‖μ‖'s share in
    its residual. The random rotation: principal coordinates pile a row's energy into a few
    large values, whose bf16 rounding (8 bits, relative) would cost ~30× the error of the
    original coordinates; rotated, the energy spreads evenly again."""
    torch = _torch()
    n, d = keys.shape
    rng = np.random.default_rng(seed)
    take = np.sort(rng.choice(n, size=min(n, max(4 * dim, 16384)), replace=False))
    a = torch.as_tensor((np.asarray(keys[take], np.float64) - mean).astype(np.float32))
    q = min(dim - 1, *a.shape)
    cols = [torch.as_tensor(mean, dtype=torch.float64)[:, None]]
    if q > 0:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            _, _, v = torch.pca_lowrank(a, q=q, center=False, niter=3)
        cols.append(v.double())
    if 1 + q < dim:  # fewer sampled rows than dim: seeded random directions fill the rest
        cols.append(torch.as_tensor(rng.standard_normal((d, dim - 1 - q))))
    basis, r = torch.linalg.qr(torch.cat(cols, dim=1))
    basis = basis * torch.sign(torch.diagonal(r))[None, :]
    rot, _ = torch.linalg.qr(torch.as_tensor(rng.standard_normal((dim, dim))))
    basis = basis @ rot
    basis, _ = torch.linalg.qr(basis)  # orthonormal to float64's precision after the product
    return basis.numpy()


def _chunked_mean(keys: np.ndarray) -> np.ndarray:
    mean = np.zeros(keys.shape[1])
    for s in range(0, len(keys), 16384):
        mean += keys[s : s + 16384].sum(0, dtype=np.float64)
    return mean / len(keys)
