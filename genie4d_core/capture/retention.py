"""Retention of capture recordings: delete what is too old, then the oldest until the total fits.

Only files this server writes (``capture_*.mcap``, plus their ``.tmp`` partials) are ever considered; everything
else in the directory is left alone, and recordings still being written (``protect``) are never deleted.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from genie4d_core.capture.config import RetentionPolicy

log = logging.getLogger("genie4d.capture.retention")
RECORDING_GLOB = "capture_*.mcap"


@dataclass
class RetentionResult:
    deleted: list[Path] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)
    total_bytes_after: int = 0


def apply_retention(directory: Path | str, policy: RetentionPolicy, now: float | None = None,
                    protect: set[Path] | frozenset[Path] = frozenset()) -> RetentionResult:
    directory = Path(directory)
    now = time.time() if now is None else now
    result = RetentionResult()
    if not directory.is_dir():
        return result
    protected = {Path(p).resolve() for p in protect}
    entries = []
    for path in directory.glob(RECORDING_GLOB):
        if not path.is_file() or path.is_symlink():
            continue
        st = path.stat()
        entries.append((st.st_mtime, path.name, path, st.st_size))
    entries.sort()  # oldest first (name breaks ties so the order is deterministic)
    survivors = []
    for mtime, _, path, size in entries:
        too_old = policy.max_age_s is not None and now - mtime > policy.max_age_s
        if too_old and path.resolve() not in protected:
            _delete(path, result, f"older than {policy.max_age_s:.0f} s")
        else:
            survivors.append((path, size))
    total = sum(size for _, size in survivors)
    if policy.max_total_bytes is not None:
        remaining = []
        for path, size in survivors:
            if total > policy.max_total_bytes and path.resolve() not in protected:
                _delete(path, result, f"total {total} B over {policy.max_total_bytes} B")
                total -= size
            else:
                remaining.append((path, size))
        survivors = remaining
    result.kept = [p for p, _ in survivors]
    result.total_bytes_after = total
    return result


def _delete(path: Path, result: RetentionResult, why: str) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        return
    log.info("retention: deleted %s (%s)", path.name, why)
    result.deleted.append(path)
