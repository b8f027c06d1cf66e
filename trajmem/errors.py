"""The trajmem error hierarchy.

Every error the library raises on bad input is a :class:`TrajmemError`. Each subclass also
derives from the matching builtin (``ValueError``, ``KeyError``, ``OSError``) so that callers
who catch the builtin keep working. Messages name the problem and the offending value.
"""

from __future__ import annotations


class TrajmemError(Exception):
    """Base class of every error trajmem raises on purpose."""


class ShapeError(TrajmemError, ValueError):
    """An array has the wrong number of dimensions or the wrong size along one."""


class DtypeError(TrajmemError, TypeError):
    """An array has a dtype that cannot be used (complex, object, strings, ...)."""


class NonFiniteError(TrajmemError, ValueError):
    """An input holds NaN or infinite values."""


class EmptyInputError(TrajmemError, ValueError):
    """An input that needs at least one row has none."""


class ZeroNormError(TrajmemError, ValueError):
    """A user-supplied key or query has zero norm, so it has no direction."""


class InvalidKError(TrajmemError, ValueError):
    """``k`` is outside ``1..len(memory)`` (after exclusions)."""


class FingerprintMismatchError(TrajmemError, ValueError):
    """A query lives in the space of another encoder than the one that built the memory."""


class MissingFingerprintError(TrajmemError, ValueError):
    """A bare array was passed as a query with neither ``fingerprint=`` nor ``unchecked=True``."""


class DuplicateIdError(TrajmemError, ValueError):
    """Memory ids are not unique."""


class MetadataError(TrajmemError, ValueError):
    """A metadata column or an exclusion refers to something that does not fit."""


class DataFileError(TrajmemError, OSError):
    """A data file is missing, unreadable or does not follow the expected schema."""


class StorageError(TrajmemError, OSError):
    """A memory file is unreadable, truncated, corrupted, foreign or of an unsupported version."""


class ConcurrentWriteError(StorageError):
    """A save or append would overwrite what another writer saved: the path's lineage moved on
    since this memory was loaded or saved, it holds another memory, or its writer lock is held."""


class ConfigError(TrajmemError, ValueError):
    """A configuration value is out of range or of the wrong kind."""


class CheckpointError(TrajmemError, ValueError):
    """A training state or checkpoint does not fit what it is loaded into (another model width,
    other training settings)."""


class ExclusionWarning(UserWarning):
    """An ``exclude=`` of a search that removes no row: none of its values occurs in the
    column (queries from logs the memory does not hold, or a mistake)."""


__all__ = [
    "ExclusionWarning",
    "TrajmemError",
    "ShapeError",
    "DtypeError",
    "NonFiniteError",
    "EmptyInputError",
    "ZeroNormError",
    "InvalidKError",
    "FingerprintMismatchError",
    "MissingFingerprintError",
    "DuplicateIdError",
    "MetadataError",
    "DataFileError",
    "StorageError",
    "ConcurrentWriteError",
    "ConfigError",
    "CheckpointError",
]
