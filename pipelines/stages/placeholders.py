"""Messages a report may publish: the run's folders (dataset root, cache, ...) written as placeholders,
so that a report holds no path of the machine that made it (the report and its city part use it)."""

from __future__ import annotations

from collections.abc import Sequence


def portable(message: str, places: Sequence[tuple[str, str]]) -> str:
    """`message` with each folder of `places` (longest first) written as its placeholder."""
    for folder, placeholder in sorted(places, key=lambda p: -len(p[0])):
        if folder:
            message = message.replace(folder.rstrip("/"), placeholder)
    return message
