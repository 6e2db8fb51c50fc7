"""Where a result came from: the seed, the code, the exact scenario and when it started.

``contiq run``'s summary and every sweep or search row carry :func:`provenance`, so that a
stored number can be traced to the code that produced it and rerun: ``scenario_sha256`` is
the hash of the validated scenario (defaults filled in), so two runs with the same hash ran
the same experiment however their files were written.
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from service import __version__
from service.config.scenario import Scenario

#: The source tree these modules were imported from (a git checkout, or site-packages).
_ROOT = Path(__file__).resolve().parents[1]


def utc_now() -> str:
    """The time now, UTC, ISO 8601 to the millisecond (``2026-12-15T16:40:38.123+00:00``)."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@functools.lru_cache(maxsize=1)
def git_describe() -> str | None:
    """``git describe --always --dirty`` of the checkout this code runs from; None when it
    is not a checkout (an installed wheel) or git is not there."""
    if not (_ROOT / ".git").exists():  # a file in a worktree, a folder in a clone
        return None
    try:
        out = subprocess.run(
            ["git", "-C", str(_ROOT), "describe", "--always", "--dirty"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def version_info() -> dict[str, str | None]:
    """``{package: the installed version, git: git_describe()}``."""
    return {"package": __version__, "git": git_describe()}


def scenario_sha256(sc: Scenario) -> str:
    """SHA-256 of the validated scenario's canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(
        sc.model_dump(mode="json"), sort_keys=True, separators=(",", ":"), ensure_ascii=False
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def provenance(sc: Scenario, started_utc: str | None = None) -> dict[str, Any]:
    """``{seed, version: {package, git}, scenario_sha256, started_utc}`` of a run of ``sc``."""
    return {
        "seed": sc.seed,
        "version": version_info(),
        "scenario_sha256": scenario_sha256(sc),
        "started_utc": started_utc if started_utc is not None else utc_now(),
    }
