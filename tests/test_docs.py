"""The python examples of the README and the docs pages, and the notebooks, run as written."""

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str) -> None:
    exec(compile(code, "<doc>", "exec"), {"__name__": "__doc_example__"})


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_python_examples_in_the_docs_run(path):
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
    if path.name in ("README.md", "getting-started.md", "monte-carlo.md", "tuning.md"):
        assert blocks, f"{path.name} has no python example"
    for block in blocks:
        _run(block)


@pytest.mark.notebooks
@pytest.mark.parametrize("path", sorted((ROOT / "notebooks").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_code_cells_run(path):
    """Every notebook's code cells run top to bottom (CI: `pytest -m notebooks`)."""
    cells = json.loads(path.read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    assert code.strip()
    _run(code)
