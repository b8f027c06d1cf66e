"""Locations that are local paths or fsspec URLs: joining, existence, reading and atomic
writing of small text files (manifests, pointers)."""

from __future__ import annotations

from pathlib import Path

from . import atomic
from .fsspec_store import filesystem, is_url, put


def join(root: str | Path, name: str) -> str:
    """``root/name`` for a local path or a URL."""
    return f"{str(root).rstrip('/')}/{name}" if is_url(str(root)) else str(Path(root) / name)


def exists(path: str | Path, storage_options: dict | None = None) -> bool:
    """Whether ``path`` (a local path or a URL) exists."""
    if is_url(str(path)):
        fs, p = filesystem(str(path), storage_options)
        return bool(fs.exists(p))
    return Path(path).exists()


def read_text(path: str, storage_options: dict | None) -> str:
    """The text at ``path`` (a local path or a URL)."""
    if is_url(path):
        fs, p = filesystem(path, storage_options)
        return fs.cat_file(p).decode()
    return Path(path).read_text()


def write_text_atomic(path: str, text: str, storage_options: dict | None) -> None:
    """Put ``text`` at ``path`` so that a reader sees the old content or the new, never a part."""
    if is_url(path):
        put(path, text.encode(), storage_options)
        return
    atomic.write_text(path, text)
