"""What changed between the versions of a table, so that a reader handed an older file says what
changed instead of only "missing column" (docs/data.md, "Versions").

Each table module keeps `CHANGES = {version: "what that version changed"}`; `check_version` reads
the version a file was written with (its schema metadata) and refuses another one by naming the
changes between the two. A table without version metadata (built in memory) is not checked here.
"""

from __future__ import annotations

from collections.abc import Mapping

import pyarrow as pa

from data_specs.common import ContractError, metadata_key


def written_version(table: pa.Table, name: str) -> int | None:
    """The version `table` was written with, or None when its schema does not say."""
    metadata = table.schema.metadata or {}
    raw = metadata.get(metadata_key(name))
    if raw is None:
        return None
    try:
        return int(raw.decode())
    except ValueError:
        return None


def check_version(table: pa.Table, name: str, version: int, changes: Mapping[int, str], source: str | None) -> None:
    """Refuse a file written with another version of the table's contract, naming what changed."""
    written = written_version(table, name)
    if written is None or written == version:
        return
    if written > version:
        raise ContractError(name, source, "*", None,
                            f"written with version {written}, newer than this reader's version {version}")
    since = "; ".join(f"version {v}: {changes[v]}" for v in range(written + 1, version + 1) if v in changes)
    raise ContractError(name, source, "*", None,
                        f"written with version {written}, this reader reads version {version} ({since})")
