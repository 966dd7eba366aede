"""docs/schema.md documents every column of every table of schema v1."""

from __future__ import annotations

from conftest import REPO

from emp_data.schema import TABLES


def test_every_column_is_documented():
    doc = (REPO / "docs" / "schema.md").read_text()
    for table, cols in TABLES.items():
        section = doc.split(f"### `{table}`", 1)
        assert len(section) == 2, f"table {table} not documented"
        body = section[1].split("###", 1)[0]
        for name, col in cols.items():
            assert f"| `{name}` |" in body, f"{table}.{name} not documented"
            assert (("string" in body.split(f"| `{name}` |", 1)[1].split("\n", 1)[0]) if col.is_string
                    else col.dtype in body.split(f"| `{name}` |", 1)[1].split("\n", 1)[0]), f"{table}.{name} dtype"
