"""The one-line argument errors every command line shares (pemjax, benchmarks, experiments):
``<prog>: error: <message>`` on stderr, exit status 2, nothing else printed."""
from __future__ import annotations

import argparse
import functools
import sys
from typing import Callable, List, NoReturn, Sequence


def fail(prog: str, message: str) -> NoReturn:
    print(f"{prog}: error: {message}", file=sys.stderr)
    sys.exit(2)


def failer(prog: str) -> Callable[[str], NoReturn]:
    """``fail(message)`` for ``prog``."""
    return functools.partial(fail, prog)


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (argparse's default prints the usage first):
    ``<prog>: error: <message> (<hint>)``, exit 2. ``prog`` names the command."""

    def hint(self) -> str:
        return "see --help"

    def error(self, message) -> NoReturn:
        fail(self.prog.split()[0], f"{message} ({self.hint()})")


def comma_list(text: str, flag: str, allowed: Sequence[str], fail: Callable[[str], None]) -> List[str]:
    """``"a,b"`` -> ``["a", "b"]``, each checked against ``allowed``; ``fail(message)`` otherwise."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        fail(f"{flag} is empty; give a comma-separated list from: {', '.join(allowed)}")
    for t in items:
        if t not in allowed:
            fail(f"{flag}: unknown {t!r}; valid: {', '.join(allowed)}")
    return items
