"""Writing scenario data as TOML (the inverse of ``tomllib.loads`` on what it reads).

The document itself is ``tomli_w``'s; this module adds what scenario files need around it:
``None`` values are dropped (TOML has no null; an absent field takes its default), a header
becomes comment lines, and :func:`value` renders one value on its own (a ``--set`` item's
right-hand side), always inline.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import tomli_w


def _without_none(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _without_none(x) for k, x in v.items() if x is not None}
    if isinstance(v, (list, tuple)):
        return [_without_none(x) for x in v if x is not None]
    return v


def _key(k: str) -> str:
    # tomli_w quotes a key only when it must; "k = 0" then gives us its spelling.
    return tomli_w.dumps({k: 0}).rpartition(" = ")[0]


def value(v: Any) -> str:
    """One value as an inline TOML literal: bool, int, float, str, list, dict."""
    v = _without_none(v)
    if isinstance(v, Mapping):
        # An inline table: tomli_w would write a dict as a [table] of its own.
        items = [f"{_key(str(k))} = {value(x)}" for k, x in v.items()]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    if isinstance(v, (list, tuple)):
        # Inline as well, also for a list of dicts (tomli_w may make it an array of tables).
        return "[" + ", ".join(value(x) for x in v) + "]"
    try:
        line = tomli_w.dumps({"v": v})
    except TypeError as exc:
        raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML") from exc
    return line.removeprefix("v = ").removesuffix("\n")


def dumps(data: dict[str, Any], header: str = "") -> str:
    """``data`` as a TOML document; ``header`` lines are written first as comments."""
    comments = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    body = tomli_w.dumps(_without_none(data))
    return comments + ("\n" if comments and body else "") + body
