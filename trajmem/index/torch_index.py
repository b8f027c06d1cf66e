"""The torch backend of the exact and reduced indexes (the ``torch`` extra).

Keys live as a torch tensor on a chosen device (``cpu``, ``cuda``); :meth:`TorchIndex.search`
takes torch tensors and returns torch tensors on that device, with no numpy round trip.

Three shortlist stages, then the canonical float64 re-score of docs/conventions.md:

- ``precision="float32"``: exact, as the flat index: every row within :func:`shortlist_slack`
  of the K-th float32 score is kept, so results are bit-identical to numpy's.
- ``precision="bfloat16"`` (opt-in): centred keys ``k − μ`` in bf16 (the term ``q·μ`` is the
  same for every row and is dropped), so the rounding error scales with ``‖k − μ‖`` instead of
  ``‖k‖``. bf16 matmuls round their output to bf16 too (8 significant bits); to keep that error
  small where it matters, each query carries one extra column ``−c_q`` against a column of
  ones in the keys, with ``c_q`` an estimate of its K-th centred score from a seeded sample of
  rows, so the products near the K-th score come out near zero, where bf16 is fine-grained.
  Every row whose bf16 score can still tie or beat the true K-th score, given a bound on the
  bf16 error (:func:`_kept`), goes to the re-score, and the ``ceil(α·K)`` best rows in any
  case (α = 1 by default): so the re-score sees the true top-K, and the result is exact,
  whenever each score's error is within its bound (a 6σ bound of the keys' and the query's
  rounding to bf16, :func:`float32_error_bound` for AMX's float32 sums, and the output's own
  rounding to bf16 in full). Where scores are denser than bf16 resolves (standstill queries
  among thousands of near-standstill rows) the shortlist grows instead of losing rows. The K
  best by bf16 are passed on as ``likely``
  (:class:`~trajmem.index.base.Shortlists`): the re-score takes them to float64 at once and
  sends only the rest through its float32 prefilter.
- ``precision="bfloat16", dim=r``: the same stage on the bf16 coordinates ``Vᵀ(k − μ)`` in an
  orthonormal basis ``V (d, r)`` of the mean and the leading principal directions (randomly
  rotated, :func:`_pca_basis`); each row's residual norm ``ρ`` joins its error bound as
  ``‖q − VVᵀq‖·ρ``, so the shortlist still holds the true top-K, from a scan ``d/r`` times
  smaller.
- ``reduced=``: the projected keys of a :class:`ReducedIndex` as a tensor (float32).

On the CPU the re-score runs the canonical code of :mod:`~trajmem.index.canonical` on
zero-copy views; on CUDA it gathers the shortlisted rows on the device and sums in float64
there. Either way each score is rounded to float32 as the exact inner product would be
(:func:`~trajmem.index.rounding.correctly_rounded`), so ids and scores are bit-identical to
the numpy backends whatever order the float64 sums took.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..errors import ConfigError, InvalidKError, NonFiniteError, ShapeError, ZeroNormError
from .base import RowFilter, Shortlists
from .canonical import canonical_topk
from .rounding import correctly_rounded, float32_error_bound, float64_error_bound, shortlist_slack

Precision = Literal["float32", "bfloat16"]
_PAD = 32  # bf16 keys get 32 extra columns (the offset column, then zeros): AMX tiles stay whole
_SAMPLE = 4096


def _torch():
    try:
        import torch
    except ImportError:
        raise ConfigError("the torch backend needs the 'torch' extra: pip install trajmem[torch]") from None
    return torch


def _device(torch, device: object):
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"unknown device {device!r}: use 'cpu' or 'cuda[:n]' ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} was asked for but torch sees no CUDA device here")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r} is not supported: use 'cpu' or 'cuda[:n]'")
    return dev


@dataclass(frozen=True)
class TorchResult:
    """Torch tensors on the index's device: ``ids (B, K)`` int64 memory ids, ``scores (B, K)``
    float32 canonical scores (descending), ``rows (B, K)`` int64 row numbers."""

    ids: Any
    scores: Any
    rows: Any


class TorchIndex:
    """Keys ``(N, d)`` as a torch tensor on ``device``; see the module docstring."""

    def __init__(
        self,
        keys: np.ndarray,
        ids: np.ndarray,
        *,
        device: str = "cpu",
        precision: Precision = "float32",
        alpha: float | None = None,
        dim: int | None = None,
        reduced: Any = None,
        fingerprint: str | None = None,
        normalization: str = "flat",
        latent_shape: tuple[int, int] | None = None,
        seed: int = 42,
    ) -> None:
        torch = _torch()
        if precision not in ("float32", "bfloat16"):
            raise ConfigError(f"precision must be 'float32' or 'bfloat16', got {precision!r}")
        if alpha is not None and not (
            isinstance(alpha, (int, float)) and not isinstance(alpha, bool) and alpha >= 1
        ):
            raise ConfigError(f"alpha must be a number >= 1, got {alpha!r}")
        if reduced is not None and precision != "float32":
            raise ConfigError("the reduced torch index runs in float32; drop precision= or reduced=")
        if dim is not None and precision != "bfloat16":
            raise ConfigError(
                f"dim= projects the bf16 keys; it needs precision='bfloat16' (got {precision!r})"
            )
        if dim is not None and (
            isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or not 1 <= dim < keys.shape[1]
        ):
            raise ConfigError(f"dim must be an integer in 1..{keys.shape[1] - 1}, got {dim!r}")
        self.device = _device(torch, device)
        self.precision = precision
        default = reduced.alpha if reduced is not None else 1.0 if precision == "bfloat16" else 2.0
        self.alpha = float(default if alpha is None else alpha)
        self.fingerprint = fingerprint
        self.normalization = normalization
        self.latent_shape = latent_shape or (1, keys.shape[1])
        self.n, self.d = keys.shape
        self._keys_np = keys  # the canonical re-score reads these float32 keys
        self._ids_np = np.asarray(ids, np.int64)
        self.ids = torch.tensor(self._ids_np, device=self.device)
        self.reduced = reduced
        cpu = self.device.type == "cpu"
        # float32 keys on the device: on the CPU a zero-copy view of the memory's keys
        with warnings.catch_warnings():  # the keys are read-only; torch is never asked to write
            warnings.simplefilter("ignore", UserWarning)
            self.keys = (
                torch.from_numpy(np.asarray(keys))
                if cpu
                else torch.as_tensor(np.asarray(keys), device=self.device)
            )
        self.scan = None
        if reduced is not None:
            self.components = torch.as_tensor(reduced.components, device=self.device)
            self.scan = torch.as_tensor(reduced.z, device=self.device)
        elif precision == "bfloat16":
            self._build_bf16(keys, dim, seed)
        self.name = (
            "torch"
            if reduced is None and precision == "float32"
            else ("torch:reduced" if reduced is not None else "torch:bfloat16")
            + ("" if dim is None else f"-{int(dim)}")
        )

    def _build_bf16(self, keys: np.ndarray, dim: int | None, seed: int) -> None:
        """The bf16 scan: centred keys ``k − μ`` ``(N, d)``, or with ``dim`` their coordinates
        ``z = Vᵀ(k − μ)`` ``(N, dim)`` in an orthonormal basis ``V`` of the keys' leading
        principal directions, with each row's residual norm ‖(k − μ) − Vz‖ (float64 sums) for
        the certificate; plus a column of ones for the offset, padding, norms and a sample."""
        torch = _torch()
        mean = np.asarray(keys, np.float64).mean(0) if self.n <= 16384 else _chunked_mean(keys)
        self.mean = torch.as_tensor(mean.astype(np.float32), device=self.device)
        self.basis = None
        self._resid = None
        if dim is not None:
            self.basis = torch.as_tensor(_pca_basis(keys, mean, int(dim), seed), device=self.device)
        width = self.d if self.basis is None else int(dim)
        self._width = width
        scan = torch.zeros((self.n, width + _PAD), dtype=torch.bfloat16, device=self.device)
        var = torch.zeros(width, dtype=torch.float64, device=self.device)
        norms = torch.empty(self.n, dtype=torch.float32, device=self.device)
        resid = None if self.basis is None else torch.empty(self.n, dtype=torch.float64, device=self.device)
        mean64 = torch.as_tensor(mean, device=self.device)
        for s in range(0, self.n, 4096):
            blk = torch.as_tensor(np.asarray(keys[s : s + 4096]), device=self.device)
            if self.basis is None:
                var += ((blk.double() - mean64) ** 2).sum(0)
                b16 = (blk - self.mean).to(torch.bfloat16)
            else:
                c = blk.double() - mean64
                z = c @ self.basis
                var += (z * z).sum(0)
                resid[s : s + len(z)] = _residual_norm(c, z)
                b16 = z.to(torch.bfloat16)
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

    # -- bytes -----------------------------------------------------------------------------
    @property
    def nbytes(self) -> int:
        """Bytes of the scan structure (the float32 keys themselves for the exact index)."""
        if self.scan is None:
            return int(self.keys.numel() * 4)
        if self.reduced is None:
            extra = 0 if self.basis is None else self.basis.numel() * 8 + self._resid.numel() * 4
            return int((self.scan.numel() + self._sample_scan.numel()) * 2 + self._norms.numel() * 4 + extra)
        extra = self.components.numel() * 4 if self.reduced is not None else 0
        return int(self.scan.numel() * self.scan.element_size() + extra)

    # -- queries ---------------------------------------------------------------------------
    def query_keys(self, query: Any, *, fingerprint: str | None = None, unchecked: bool = False):
        """Unit float32 query keys ``(B, d)`` on the device from latents ``(B, T, D)``/``(T, D)``
        or keys ``(B, d)``/``(d,)`` (a torch tensor), after the fingerprint check."""
        from ..errors import FingerprintMismatchError, MissingFingerprintError

        torch = _torch()
        if not isinstance(query, torch.Tensor):
            raise ConfigError(f"TorchIndex.search takes a torch tensor, got {type(query).__name__}")
        if fingerprint is None and not unchecked:
            raise MissingFingerprintError(
                "a tensor query needs fingerprint=<the encoder's fingerprint> (or unchecked=True)"
            )
        if fingerprint is not None and self.fingerprint is not None and fingerprint != self.fingerprint:
            raise FingerprintMismatchError(
                f"the query was made by encoder {fingerprint} but the memory was built by {self.fingerprint}"
            )
        if query.device != self.device:
            raise ConfigError(f"the query is on {query.device} but the index is on {self.device}")
        if not (query.is_floating_point()):
            raise ConfigError(f"query must be a floating-point tensor, got {query.dtype}")
        t, dd = self.latent_shape
        q = query
        if q.dim() == 1 or (q.dim() == 2 and tuple(q.shape) == (t, dd) and q.shape[1] != self.d):
            q = q.reshape(1, -1)
        q = q.reshape(q.shape[0], -1)
        if q.shape[1] != self.d or q.shape[0] == 0:
            raise ShapeError(
                f"query must have shape (B, {self.d}) or (B, {t}, {dd}), got {tuple(query.shape)}"
            )
        if not torch.isfinite(q).all():
            bad = torch.nonzero(~torch.isfinite(q).all(1))[:, 0].tolist()
            raise NonFiniteError(f"the query holds NaN or infinite values (rows {bad[:5]})")
        return _normalize(q, query, self.normalization, (t, dd))

    # -- shortlists ------------------------------------------------------------------------
    def _approx(self, q):
        """float32 scores ``(b, N)`` of the exact and reduced stages (bf16: :meth:`_bf16_scores`)."""
        if self.reduced is not None:
            return (q @ self.components.T) @ self.scan.T
        return q @ self.keys.T

    def _torch_shortlists(self, q, k: int, alpha: float, row_filter: RowFilter | None):
        """Per query, a 1-D int64 tensor of candidate rows (device), and for the bf16 stage a
        bool tensor of the same length marking the rows among its K best (``None`` else): the
        hint :func:`canonical_topk` uses to skip its float32 prefilter for them."""
        torch = _torch()
        b = len(q)
        step = max(1, min(256, (1 << 28) // (4 * max(self.n, 1))))
        out = []
        likely: list | None = [] if self.precision == "bfloat16" and row_filter is None else None
        for s in range(0, b, step):
            qq = q[s : s + step]
            cutoff = None
            m = int(min(self.n, np.ceil(alpha * k)))
            if self.precision == "bfloat16" and self.reduced is None:
                scores, cutoff, err = self._bf16_scores(qq, k, m)
            else:
                scores = self._approx(qq)
            if row_filter is not None:
                scores = scores.float() if scores.dtype != torch.float32 else scores
                _apply_filter(row_filter, scores, s)
            if row_filter is not None:
                finite = torch.isfinite(scores).sum(1)
                if (finite < k).any():
                    raise InvalidKError(f"k={k} exceeds the rows left after exclusions ({int(finite.min())})")
            if self.precision == "float32" and self.reduced is None:
                kth = torch.topk(scores, k, dim=1, sorted=False).values.min(1).values
                keep = scores >= (kth - np.float32(shortlist_slack(self.d)))[:, None]
                out.extend(torch.nonzero(row)[:, 0] for row in keep)
            elif cutoff is not None and row_filter is None:
                for rows, hint in _top_above(scores, cutoff, m, err, (self._norms, self._resid), k):
                    out.append(rows)
                    likely.append(hint)
            elif cutoff is not None:  # bf16 with exclusions: the same certificate, whole rows
                e = _row_err(err, self._norms, self._resid)
                keep = _kept(scores, e, k, m)[0] & torch.isfinite(scores)
                out.extend(torch.nonzero(row)[:, 0] for row in keep)
            else:
                top = torch.topk(scores, m, dim=1, sorted=False)
                out.extend(r[torch.isfinite(v)] for r, v in zip(top.indices, top.values))
        return out, likely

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
        torch = _torch()
        w = self._width
        resid = None
        if self.basis is None:
            proj = qq
        else:  # float64, so that the projection's own error is ~1e-13, not float32's ~1e-5
            q64 = qq.double()
            proj = q64 @ self.basis
            resid = (_residual_norm(q64, proj) * (1 + 1e-6)).float() * (1 + 2.0**-23)
        qb = torch.zeros((len(qq), w + _PAD), dtype=torch.bfloat16, device=self.device)
        qb[:, :w] = proj.to(torch.bfloat16)
        est = (qb @ self._sample_scan.T).float()  # (b, S): centred scores of a seeded sample
        n_s = est.shape[1]

        def rank(x: int) -> int:
            return int(min(n_s - 1, max(0, np.ceil(x * n_s / self.n) - 1)))

        srt = torch.topk(est, rank(4 * m) + 1, dim=1).values
        c = srt[:, rank(k)]
        c_b = c.to(torch.bfloat16)
        qb[:, w] = -c_b
        # one query: a matrix-vector product (70–77 ms here against 170–206 ms for a one-column
        # matmul, N = 110,335); small batches: (N, d) @ (d, b) (its transpose used as a view)
        # runs ~15 % faster than (b, d) @ (d, N); from ~128 queries the latter is faster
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
        torch = _torch()
        u = 2.0**-8
        return 6.0 * u * np.sqrt(2.0 / 3.0) * torch.sqrt((qq.float() ** 2) @ self._var)

    def shortlists(
        self,
        queries32: np.ndarray,
        k: int,
        *,
        row_filter: RowFilter | None = None,
        alpha: float | None = None,
    ) -> Sequence[np.ndarray]:
        """The :class:`Index` protocol for ``TrajectoryMemory.search``: numpy in and out."""
        torch = _torch()
        q = torch.as_tensor(np.ascontiguousarray(queries32), device=self.device)
        rows, likely = self._torch_shortlists(q, k, self.alpha if alpha is None else float(alpha), row_filter)
        out = Shortlists(r.cpu().numpy().astype(np.int64, copy=False) for r in rows)
        if likely is not None:
            out.likely = [h.cpu().numpy() for h in likely]
        return out

    # -- search ----------------------------------------------------------------------------
    def search(
        self,
        query: Any,
        k: int,
        *,
        fingerprint: str | None = None,
        unchecked: bool = False,
        alpha: float | None = None,
    ) -> TorchResult:
        """Top-``k`` with canonical scores, torch in and out (on the index's device)."""
        torch = _torch()
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= self.n:
            raise InvalidKError(f"k={k!r} is outside 1..len(memory) = 1..{self.n}")
        q = self.query_keys(query, fingerprint=fingerprint, unchecked=unchecked)
        short, likely = self._torch_shortlists(q, int(k), self.alpha if alpha is None else float(alpha), None)
        if self.device.type == "cpu":
            rows, scores = canonical_topk(
                self._keys_np,
                [r.numpy() for r in short],
                q.numpy().astype(np.float64),
                self._ids_np,
                int(k),
                likely=None if likely is None else [h.numpy() for h in likely],
            )
            rows_t, scores_t = torch.from_numpy(rows), torch.from_numpy(scores)
        else:
            rows_t, scores_t = _device_canonical(self.keys, self._keys_np, short, q, self.ids, int(k))
        return TorchResult(ids=self.ids[rows_t], scores=scores_t, rows=rows_t)


def _normalize(q, given, normalization: str, latent_shape: tuple[int, int]):
    """Unit float32 keys ``(B, T·D)`` exactly as :func:`trajmem.keys.normalize` makes them:
    float64 norms, one rounding to float32, unit float32 rows kept bit for bit."""
    torch = _torch()
    t, d = latent_shape
    part = q.to(torch.float64).reshape(len(q), t, d)
    peak = part.abs().amax(dim=(1, 2))
    extreme = (peak > 1e150) | ((peak < 1e-150) & (peak > 0))
    if bool(extreme.any()):
        part[extreme] /= peak[extreme, None, None]
    tol = 2.0**-23
    if normalization == "flat":
        norms = torch.sqrt(torch.einsum("ntd,ntd->n", part, part))
        zero = norms <= np.finfo(np.float64).tiny
        unit = (norms - 1.0).abs() <= tol
        denom = norms[:, None, None]
    else:
        norms = torch.linalg.vector_norm(part, dim=2)
        zero = (norms <= np.finfo(np.float64).tiny).any(1)
        unit = ((norms * np.sqrt(t) - 1.0).abs() <= tol).all(1)
        denom = norms[:, :, None] * np.sqrt(t)
    if bool(zero.any()):
        raise ZeroNormError(
            f"query rows {torch.nonzero(zero)[:, 0].tolist()[:5]} have zero norm: a zero vector "
            "has no direction and cannot be a key"
        )
    out = (part / denom).reshape(len(q), t * d).to(torch.float32)
    if q.dtype == torch.float32 and bool(unit.any()):
        out[unit] = q.reshape(len(q), t * d)[unit]
    return out.contiguous()


#: bf16's unit roundoff (8 significant bits), with room for the division in |x| <= |v|/(1 − u)
_BF16_REL = 2.0**-8 * (1 + 2.0**-7)


def _kept(vals, err, k: int, m: int):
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
    a = _BF16_REL
    pos = vals >= 0
    hi = torch.where(pos, vals * (1 + a), vals * (1 - a)) + err
    lo = torch.where(pos, vals * (1 - a), vals * (1 + a)) - err
    kth_lo = torch.topk(lo, k, dim=-1).values[..., -1:]
    keep = hi >= kth_lo
    if m > k:  # the K best are kept already (lo grows with v: the K-th v is at least kth_lo)
        keep |= vals >= torch.topk(vals, m, dim=-1).values[..., -1:]
    return keep, kth_lo


def _row_err(err, norms, resid, i: int | None = None, idx=None):
    """The error bound of :meth:`TorchIndex._bf16_scores` per (query, row): ``(b, N)`` for all
    queries and rows, or ``(len(idx),)`` for query ``i`` and rows ``idx``."""
    base, slope, rq = err
    if i is None:
        e = base[:, None] + slope[:, None] * norms[None, :]
        return e if rq is None else e + rq[:, None] * resid[None, :]
    n = norms if idx is None else norms[idx]
    e = base[i] + slope[i] * n
    return e if rq is None else e + rq[i] * (resid if idx is None else resid[idx])


def _top_above(scores, cutoff, m: int, err, rownorms, k: int) -> list:
    """Per row, every entry of ``scores (b, N)`` that :func:`_kept` keeps, from the error bound
    of :func:`_row_err` (``err = (base, slope, resid)`` per query, ``rownorms = (norms (N,),
    residuals (N,) or None)``): all go to the re-score, with a mask of the ``k`` best among
    them (all false where more than ``4·m`` candidates came). Only entries above ``cutoff
    (b,)`` are examined where at least ``m`` lie above it and no entry below it can be kept."""
    torch = _torch()
    norms, resid = rownorms
    low = cutoff.to(scores.dtype)
    low = torch.where(low.float() > cutoff, torch.nextafter(low, torch.full_like(low, -1.0)), low)
    mask = (scores >= low[:, None]).contiguous()  # low <= cutoff: never fewer rows than the cutoff keeps
    hit = torch.nonzero(mask)
    bounds = torch.searchsorted(hit[:, 0].contiguous(), torch.arange(len(scores) + 1, device=scores.device))
    bounds = bounds.tolist()
    base, slope, rq = err
    # the largest hi of an entry below low (hi grows with v, and every row's norm <= the largest)
    lowf = low.float()
    below = lowf + _BF16_REL * lowf.abs() + base + slope * float(norms.max())
    if rq is not None:
        below = below + rq * float(resid.max())
    below = below.tolist()
    out = []
    for i in range(len(scores)):
        idx = hit[bounds[i] : bounds[i + 1], 1]
        whole = len(idx) < m
        if not whole:
            vals = scores[i, idx].float()
            keep, kth_lo = _kept(vals, _row_err(err, norms, resid, i, idx), k, m)
            whole = below[i] >= float(kth_lo)
        if whole:  # the subset is not enough: the whole row
            idx = torch.arange(scores.shape[1], device=scores.device)
            vals = scores[i].float()
            keep, _ = _kept(vals, _row_err(err, norms, resid, i), k, m)
        idx, vals = idx[keep], vals[keep]
        hint = torch.zeros(len(idx), dtype=torch.bool, device=scores.device)
        if len(idx) <= 4 * m:  # where bf16 cannot order the candidates its K best say nothing
            hint[torch.topk(vals, min(k, len(vals)), sorted=False).indices] = True
        out.append((idx, hint))
    return out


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


def _apply_filter(row_filter: RowFilter, scores, start: int) -> None:
    """Apply a per-query row filter to a ``(b, N)`` torch score block of queries ``start..``."""
    torch = _torch()
    b = scores.shape[0]
    for codes, qcodes in row_filter.columns:
        c = torch.as_tensor(codes, device=scores.device)
        qc = torch.as_tensor(qcodes[start : start + b], device=scores.device)
        scores[c[None, :] == qc[:, None]] = -float("inf")
    if row_filter.rows is not None:
        for i in range(b):
            rows = row_filter.rows[start + i]
            if rows is not None and len(rows):
                scores[i, torch.as_tensor(rows, device=scores.device)] = -float("inf")


def _device_canonical(keys, keys_np: np.ndarray, shortlists, q, ids, k: int):
    """The canonical re-score on the device: float64 sums there, rounded to float32 as the
    exact inner product would be (:func:`~trajmem.index.rounding.correctly_rounded`, on the
    host from the float64 sums and, for the few near a rounding midpoint, the host keys
    ``keys_np``), then the (−score, id) order: the same scores as the CPU's."""
    torch = _torch()
    rows_out, scores_out = [], []
    q64 = q.to(torch.float64)
    q64_np = q64.cpu().numpy()
    for i, r in enumerate(shortlists):
        r = torch.sort(r).values
        s64 = (keys[r].to(torch.float64) @ q64[i]).cpu().numpy()
        s32 = correctly_rounded(keys_np, r.cpu().numpy(), q64_np[i], s64)
        s32 = torch.as_tensor(s32, device=keys.device)
        # (−score, id) order: stable sort by id, then stable sort by −score
        o = torch.argsort(ids[r], stable=True)
        o = o[torch.argsort(-s32[o], stable=True)][:k]
        rows_out.append(r[o])
        scores_out.append(s32[o])
    return torch.stack(rows_out), torch.stack(scores_out)
