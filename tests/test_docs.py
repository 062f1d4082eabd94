"""The python examples of the README and the docs pages, and the notebooks, run as written."""

import base64
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str) -> None:
    exec(compile(code, "<doc>", "exec"), {"__name__": "__doc_example__"})


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# pages whose examples compile programs no other test does: run with the heaviest studies
HEAVY_PAGES = ("plots.md", "getting-started.md", "nonlinear.md", "bounds.md")
DOCS = [
    pytest.param(p, marks=pytest.mark.extended) if p.name in HEAVY_PAGES else p for p in DOCS
]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_python_examples_in_the_docs_run(path):
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
    if path.name in ("README.md", "getting-started.md", "monte-carlo.md", "tuning.md"):
        assert blocks, f"{path.name} has no python example"
    for block in blocks:
        _run(block)


# The notebooks run in the docs build (docs/hooks.py), as nbmake would run them
# (`pytest --nbmake notebooks/`); here, what the build cannot see: that each is reachable
# and starts in the precision the library's numbers need.
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
X64 = 'jax.config.update("jax_enable_x64", True)'


def _code_cells(path: Path) -> list[str]:
    cells = json.loads(path.read_text())["cells"]
    return ["".join(c["source"]) for c in cells if c["cell_type"] == "code"]


def test_every_notebook_is_a_page_listed_in_the_readme_and_starts_in_float64():
    nav = (ROOT / "mkdocs.yml").read_text()
    readme = (ROOT / "README.md").read_text()
    assert NOTEBOOKS
    for path in NOTEBOOKS:
        # the build executes every notebook, but only those in the nav can be reached
        assert f"notebooks/{path.stem}.md" in nav, f"{path.name} is not in mkdocs.yml's nav"
        assert f"`{path.stem}`" in readme, f"{path.name} is not in README.md's list"
        # float64 before anything of the library's runs (the library never sets it)
        first = _code_cells(path)[0]
        assert X64 in first and first.index(X64) < first.index("import stochplan_jax"), path.name
    quick = _code_cells(ROOT / "notebooks" / "quickstart.ipynb")
    assert any("plt.show()" in code for code in quick)  # the quickstart shows a figure


def test_notebooks_are_committed_without_outputs():
    # the docs execute them at build time (docs/hooks.py): a committed output would be
    # a stale one
    for path in NOTEBOOKS:
        for cell in json.loads(path.read_text())["cells"]:
            if cell["cell_type"] == "code":
                assert not cell["outputs"] and cell["execution_count"] is None, path.name


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_notebook_page_shows_outputs_and_figures():
    nbformat = pytest.importorskip("nbformat")
    pytest.importorskip("mkdocs")
    hooks = _load("hooks")
    v4 = nbformat.v4
    png = b"\x89PNG\r\n\x1a\n not really"
    nb = v4.new_notebook(
        cells=[
            v4.new_markdown_cell("# A title\n\nSome $x^2$ prose."),
            v4.new_code_cell(
                "print(1)\nfig",
                outputs=[
                    v4.new_output("stream", name="stderr", text="\x1b[32m 10%\r100% done\n"),
                    v4.new_output(  # the same figure twice, as Jupyter's inline backend shows it
                        "display_data", data={"image/png": base64.b64encode(png).decode()}
                    ),
                    v4.new_output(
                        "execute_result",
                        data={
                            "image/png": base64.b64encode(png).decode(),
                            "text/plain": "<Figure>",
                        },
                        execution_count=1,
                    ),
                ],
            ),
        ]
    )
    page, images = hooks.to_markdown(nb, "demo")
    assert page.startswith("# A title\n\n*This page is `notebooks/demo.ipynb`, executed")
    assert "Some $x^2$ prose." in page and "```python\nprint(1)\nfig\n```" in page
    assert "```text\n100% done\n```" in page and "<Figure>" not in page
    ((path, data),) = images.items()
    assert data == png and f"]({path})" in page


# The numbers the pages show come from docs/generate_numbers.py, between marker comments:
# the cheap blocks (and the exact columns of the Monte Carlo tables) are checked here,
# every block under `-m extended`.
gen = _load("generate_numbers")
CHEAP = [name for name, block in gen.BLOCKS.items() if block.cheap]
COSTLY = [name for name, b in gen.BLOCKS.items() if not b.cheap or b.monte_carlo]


def test_every_numbers_block_is_on_its_page_once():
    on_pages = {}
    for path in sorted((ROOT / "docs").glob("*.md")):
        for name in gen.blocks_in(path.read_text(), path.name):  # raises on a duplicate
            on_pages[name] = path.name
    assert on_pages == {name: block.page for name, block in gen.BLOCKS.items()}


def _check(name: str, monte_carlo: bool) -> None:
    block = gen.BLOCKS[name]
    current = gen.blocks_in((ROOT / "docs" / block.page).read_text())[name]
    merged = gen.merge(current, gen.render(name, monte_carlo))
    assert merged == current, (
        f"docs/{block.page}, block {name!r}, differs from docs/generate_numbers.py "
        f"(run it to rewrite the page):\n{merged}"
    )


@pytest.mark.parametrize("name", CHEAP)
def test_the_pages_show_the_exact_numbers_of_today(name):
    _check(name, monte_carlo=False)


@pytest.mark.slow  # a few minutes in one process; the cheap blocks run in the default run
def test_the_pages_show_the_numbers_of_today():
    """Every costly block as `docs/generate_numbers.py --check` computes it, in a process
    of its own: with the compiler options a user has, not the harness's (LLVM -O0, see
    conftest.py), under which the loose-tolerance rows round their last printed digit
    the other way."""
    import subprocess
    import sys

    script = ROOT / "docs" / "generate_numbers.py"
    out = subprocess.run(
        [sys.executable, str(script), "--check", *COSTLY],
        capture_output=True, text=True, timeout=1800, cwd=ROOT,
    )
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


def test_a_stale_page_fails_the_numbers_check(tmp_path):
    page = (ROOT / "docs" / "portfolio.md").read_text()
    current = gen.blocks_in(page)["portfolio-market"]
    stale = current.replace("0.191052", "0.191055")
    assert stale != current
    # a last digit one unit off is a machine's rounding, not a stale page
    assert gen.agrees(current, current.replace("0.191052", "0.191053"))
    assert not gen.agrees(current, stale)
    assert not gen.agrees(current, current.replace("0.191052", "0.19105"))
    (tmp_path / "portfolio.md").write_text(page.replace(current, stale))
    lines = []
    assert (
        gen.run(["portfolio-market"], exact=True, check=True, docs=tmp_path, log=lines.append) == 1
    )
    diff = "\n".join(lines).splitlines()
    assert any(line.startswith("+") and "0.191052" in line for line in diff), diff
    assert (
        gen.run(["portfolio-market"], exact=True, check=False, docs=tmp_path, log=lines.append) == 0
    )
    assert (tmp_path / "portfolio.md").read_text() == page
    # a Monte Carlo cell is kept as the page has it, an exact one is checked
    table = "| z | exact | MC |\n| 1.2 | 0.5 | 0.4 ± 0.1 |"
    assert gen.merge(table, f"| z | exact | MC |\n| 1.2 | 0.5 | {gen.ANY} |") == table
    assert gen.merge(table, f"| z | exact | MC |\n| 1.2 | 0.6 | {gen.ANY} |") != table
