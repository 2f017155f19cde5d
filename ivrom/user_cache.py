"""The folder where ivrom keeps what is expensive to recompute: reference EXRs
(:mod:`reference.cache`) and the fused engine's compiled kernels
(:mod:`ivrom.fused.kernel_cache`)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["user_cache_dir"]


def user_cache_dir() -> Path:
    """``$IVROM_CACHE`` if set, else ``~/.cache/ivrom``."""
    env = os.environ.get("IVROM_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "ivrom"
