"""notebooks/walkthrough.ipynb: committed without outputs, and it runs end to end with
tiny settings (read from the environment by its first code cell)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "walkthrough.ipynb"

nbformat = pytest.importorskip("nbformat")


def _read():
    return nbformat.read(NOTEBOOK, as_version=4)


def test_committed_without_outputs():
    nb = _read()
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code
    for c in code:
        assert not c.get("outputs"), f"cell with outputs: {c.source[:60]!r}"
        assert c.get("execution_count") is None
    first = code[0].source
    for var in ("NLCAP_WALKTHROUGH_SCENES", "NLCAP_WALKTHROUGH_EPOCHS", "NLCAP_WALKTHROUGH_OUT"):
        assert var in first  # the settings the test overrides


def _text(nb) -> str:
    parts = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            if o.get("output_type") == "stream":
                parts.append(o.get("text", ""))
            elif "data" in o:
                parts.append(o["data"].get("text/plain", ""))
    return "\n".join(parts)


@pytest.mark.slow
def test_walkthrough_runs_with_tiny_settings(tmp_path, monkeypatch):
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    out = tmp_path / "out"
    monkeypatch.setenv("NLCAP_WALKTHROUGH_SCENES", "40")
    monkeypatch.setenv("NLCAP_WALKTHROUGH_EPOCHS", "1")
    monkeypatch.setenv("NLCAP_WALKTHROUGH_OUT", str(out))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = _read()
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError naming the failing cell
    text = _text(nb)
    assert "40 scenes, 1 epochs" in text
    start = text.index("$ nlcap captions import")
    summary, _ = json.JSONDecoder().raw_decode(text[text.index("{", start):])
    assert summary["rejected"] == 1 and summary["reasons"] == {"unknown scenario": 1}
    assert summary["rows"] == summary["accepted"] + summary["rejected"]
    assert "largest distance between the end points" in text
    for f in ("scenes.png", "attention.png", "captions.csv", "rejected.csv"):
        assert (out / f).is_file(), f
    for run in ("run_synthetic", "run_natural"):
        assert (out / run / "checkpoint" / "model.safetensors").is_file()
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 2
    assert not list(Path(NOTEBOOK.parent).glob("*.png"))  # nothing written beside the notebook
