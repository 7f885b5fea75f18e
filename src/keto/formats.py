"""The check every keto file with a ``format`` and ``format_version`` goes through on load."""

from __future__ import annotations

from typing import Any

from keto.errors import KetoError


def check_format(doc: Any, fmt: str, version: int, where: str, kind: str) -> dict[str, Any]:
    """``doc`` (parsed JSON) if it says it is ``fmt`` at ``version``; otherwise a one-line
    KetoError naming ``where`` and what was expected, so a file of another kind or another
    keto version is refused before any of it is used."""
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise KetoError(f"{where}: not a {kind} (it holds a different kind of data: format {found!r})")
    if doc.get("format_version") != version:
        raise KetoError(f"{where}: format version {doc.get('format_version')!r}; this keto reads version {version}")
    return doc
