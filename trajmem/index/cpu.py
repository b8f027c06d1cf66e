"""What this CPU can do for the scan: its model, its vector and matrix instruction sets, and
whether bf16 arithmetic is native (AMX or AVX-512 BF16) or emulated. The bf16 indexes are fast
only where it is native: elsewhere they warn and say so in their repr, and ``trajmem info``
prints it, so a slower path is never taken silently."""

from __future__ import annotations

import functools
import platform
from pathlib import Path

#: The instruction sets the timings depend on, as ``/proc/cpuinfo`` names them.
FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile")
#: Any of these makes bf16 matrix products native.
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=1)
def features() -> dict[str, object]:
    """``{"model": str, "flags": [...] (of FLAGS), "bf16": "native (<flag>)" | "emulated" |
    "unknown"}`` of this machine's CPU (Linux: ``/proc/cpuinfo``; elsewhere unknown)."""
    info: dict[str, object] = {
        "model": platform.processor() or platform.machine(),
        "flags": [],
        "bf16": "unknown",
    }
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    have: set[str] = set()
    for line in text.splitlines():
        if line.startswith("model name"):
            info["model"] = line.split(":", 1)[1].strip()
        elif line.startswith("flags"):
            have = set(line.split(":", 1)[1].split())
            break
    info["flags"] = [f for f in FLAGS if f in have]
    native = [f for f in BF16_FLAGS if f in have]
    info["bf16"] = f"native ({native[0]})" if native else "emulated"
    return info


def summary() -> str:
    """One line for ``trajmem info``: model, flags, bf16."""
    f = features()
    return f"{f['model']}; {', '.join(f['flags']) or 'no AVX2'}; bf16 {f['bf16']}"  # type: ignore[arg-type]
