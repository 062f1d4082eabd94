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


# The notebooks run with nbmake, as a user would run them (CI: `pytest --nbmake
# notebooks/`); here, that each has code, and the quickstart a figure.
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_have_code_and_the_quickstart_a_figure():
    assert NOTEBOOKS
    for path in NOTEBOOKS:
        cells = json.loads(path.read_text())["cells"]
        assert any(c["cell_type"] == "code" and "".join(c["source"]).strip() for c in cells)
    quick = json.loads((ROOT / "notebooks" / "quickstart.ipynb").read_text())["cells"]
    assert any("plt.show()" in "".join(c["source"]) for c in quick if c["cell_type"] == "code")
