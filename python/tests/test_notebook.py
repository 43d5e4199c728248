"""The quickstart notebook runs top to bottom (its code cells in order, as a
script, with a non-interactive matplotlib backend)."""

import json
import pathlib

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def test_quickstart_runs_top_to_bottom(data, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("MARSLOC_SHARED_DATA", str(data))
    monkeypatch.chdir(EXAMPLES)
    nb = json.loads((EXAMPLES / "quickstart.ipynb").read_text())
    code = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    namespace = {"__name__": "__main__"}
    exec(compile(code, "quickstart.ipynb", "exec"), namespace)
    assert namespace["fixes"]["census"].accepted
    assert len(namespace["report"]["summary"]) == 2
