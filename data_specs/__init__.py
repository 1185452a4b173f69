"""Parquet contracts of histrackmap (`../shared/spec/data.md`), one module per table.

Each table module exposes `SCHEMA` (a pyarrow schema), `VERSION` (an int stored in the file's
metadata under `histrackmap.<table>.version`), and `validate(table_or_path, *, source=None)` which
raises `ContractError` naming the file, the column and the first bad row.
"""

from data_specs.common import ContractError, read_table, write_table

__all__ = ["ContractError", "read_table", "write_table"]
