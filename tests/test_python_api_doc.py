"""docs/python-api.md: every ```python snippet runs, in order and as written, against a real normalized
store registered under the name the page uses; the names they define hold what the page says."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow as pa
from train_fixtures import normalized_store

from emp_data.registry import register_dataset

DOC = Path(__file__).resolve().parents[1] / "docs" / "python-api.md"


def snippets() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.DOTALL)


def test_every_snippet_of_the_python_api_page_runs(tmp_path, monkeypatch, capsys):
    register_dataset("av2-val", [str(normalized_store(tmp_path / "val-norm", 6))])
    monkeypatch.chdir(tmp_path)
    code = snippets()
    assert len(code) >= 5, "the page lost its snippets"
    ns: dict = {}
    for i, snippet in enumerate(code):
        exec(compile(snippet, f"{DOC.name} snippet {i + 1}", "exec"), ns)  # noqa: S102 (our own docs)
    out = capsys.readouterr().out
    store = ns["store"]
    assert len(store) == 6 and "6 scenes" in out
    assert isinstance(ns["agents"], pa.Table) and ns["agents"].column_names == ["track_id", "object_type",
                                                                                "mean_speed"]
    assert ns["states"].height == store.num_rows("states")
    assert np.array_equal(ns["x"], store.column("states", "x")[:1000])
    assert (ns["vehicles"]["object_type"] == ns["object_types"]["vehicle"]).all()
    assert sum(r["n"] for r in ns["per_type"].to_pylist()) == store.num_rows("agents")
    assert isinstance(ns["per_type"].to_pylist()[0]["object_type"], str)  # decoded by agents_named
    assert ns["valid_states"] == ns["rows"] == int(store.column("states", "valid").sum())
    assert len(ns["ds"]) == 6 and ns["first"]["x"].shape[0] == 4
    assert ns["batch"]["x"].shape[0] == 2
