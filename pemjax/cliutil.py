"""Small helpers shared by the command lines (pemjax, benchmarks, experiments): one-line errors."""
from __future__ import annotations

from typing import Callable, List, Sequence


def comma_list(text: str, flag: str, allowed: Sequence[str], fail: Callable[[str], None]) -> List[str]:
    """``"a,b"`` -> ``["a", "b"]``, each checked against ``allowed``; ``fail(message)`` otherwise."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        fail(f"{flag} is empty; give a comma-separated list from: {', '.join(allowed)}")
    for t in items:
        if t not in allowed:
            fail(f"{flag}: unknown {t!r}; valid: {', '.join(allowed)}")
    return items
