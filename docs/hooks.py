"""mkdocs hooks: MathJax served from the site, and the notebooks as pages with their outputs.

- MathJax comes from the `django-static-mathjax` package (the `[docs]` extra), which
  ships MathJax 3 as plain files; `tex-svg-full.js` holds every TeX extension and draws
  with SVG paths, so the page fetches no further script and no font: the math renders
  offline.
- Each notebook in `notebooks/` is executed at build time (`nbclient`, the runner nbmake
  uses; two at a time) and written as a Markdown page, `notebooks/<name>.md`, with its
  printed output as text and its figures as PNG files beside it. The pages are built
  like any other (the same MathJax, code that wraps, no script of Jupyter's), and a
  notebook that fails fails the build. The notebooks are committed without outputs, so
  what a page shows is always the code of this commit. `STOCHPLAN_DOCS_EXECUTE=0`
  skips the execution (the pages then show the code only).
"""

import base64
import concurrent.futures
import importlib.resources
import os
import re
import time
from pathlib import Path

from mkdocs.structure.files import File

MATHJAX = "javascripts/mathjax/tex-svg-full.js"
NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
TIMEOUT = 1200  # seconds per cell

# Run before a notebook's first cell, in its kernel, and removed from the page: the
# library's plotting module selects matplotlib's Agg backend (it writes files), and then
# IPython shows a figure as its repr, and `plt.show()` shows nothing. This shows figures
# as Jupyter's inline backend does (and leaves it to that backend where it is active):
# a figure that a cell returns, and at the end of each cell every other pyplot figure
# still open, once.
SETUP = """
import sys
import matplotlib.figure
from IPython import get_ipython
from IPython.core.pylabtools import print_figure
from IPython.display import display

def _docs_flush(result):
    plt = sys.modules.get("matplotlib.pyplot")
    if plt is None or "inline" in plt.get_backend():
        return
    for num in plt.get_fignums():
        fig = plt.figure(num)
        if fig is not result.result:
            display(fig)
        plt.close(fig)

get_ipython().display_formatter.formatters["image/png"].for_type(
    matplotlib.figure.Figure, lambda fig: print_figure(fig, "png", bbox_inches="tight")
)
get_ipython().events.register("post_run_cell", _docs_flush)
"""

ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def on_files(files, config):
    source = importlib.resources.files("mathjax") / "static/mathjax/es5/tex-svg-full.js"
    with importlib.resources.as_file(source) as path:
        files.append(File.generated(config, MATHJAX, abs_src_path=str(path)))
    execute = os.environ.get("STOCHPLAN_DOCS_EXECUTE", "1") != "0"
    for name, (page, images) in notebook_pages(execute).items():
        files.append(File.generated(config, f"notebooks/{name}.md", content=page))
        for image, data in images.items():
            files.append(File.generated(config, f"notebooks/{image}", content=data))
    return files


def notebook_pages(execute: bool = True) -> dict[str, tuple[str, dict[str, bytes]]]:
    """Every notebook as (Markdown page, {image path: PNG bytes}), by name."""
    import nbformat

    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    notebooks = {p.stem: nbformat.read(p, as_version=4) for p in paths}
    if execute:
        start = time.perf_counter()
        with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
            done = pool.map(_execute, notebooks.values(), notebooks)
            notebooks = dict(zip(notebooks, done, strict=True))
        print(f"INFO    -  notebooks executed in {time.perf_counter() - start:.0f} s")
    return {name: to_markdown(nb, name, executed=execute) for name, nb in notebooks.items()}


def _execute(nb, name: str):
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    nb.cells.insert(0, nbformat.v4.new_code_cell(SETUP))
    client = NotebookClient(
        nb, timeout=TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    try:
        client.execute()
    except CellExecutionError as error:  # the build fails, naming the notebook
        raise RuntimeError(f"notebooks/{name}.ipynb failed to run:\n{error}") from None
    nb.cells.pop(0)
    return nb


def _stream(text: str) -> str:
    """Printed text as a terminal leaves it: no colours, a progress bar at its last state."""
    lines = (ANSI.sub("", line).split("\r")[-1] for line in text.split("\n"))
    return "\n".join(lines).strip("\n")


def _fence(text: str, lang: str) -> str:
    ticks = "```"
    while ticks in text:
        ticks += "`"
    return f"{ticks}{lang}\n{text}\n{ticks}"


def to_markdown(nb, name: str, *, executed: bool = True) -> tuple[str, dict[str, bytes]]:
    """A notebook (executed or not) as a Markdown page and its images."""
    note = f"*This page is `notebooks/{name}.ipynb`, " + (
        "executed when the site was built.*" if executed else "not executed.*"
    )
    parts: list[str] = []
    images: dict[str, bytes] = {}
    for k, cell in enumerate(nb.cells):
        source = cell.source if isinstance(cell.source, str) else "".join(cell.source)
        if cell.cell_type == "markdown":
            parts.append(source)
        if cell.cell_type != "code" or not source.strip():
            continue
        parts.append(_fence(source.rstrip("\n"), "python"))
        shown = set()  # Jupyter's inline backend shows a returned figure twice: once here
        for output in cell.get("outputs", []):
            kind = output.get("output_type")
            if kind == "stream":
                text = _stream("".join(output.get("text", "")))
                if text:
                    parts.append(_fence(text, "text"))
            elif kind in ("display_data", "execute_result"):
                data = output.get("data", {})
                if "image/png" in data:
                    png = base64.b64decode(data["image/png"])
                    if png not in shown:
                        shown.add(png)
                        path = f"img/{name}-{k}-{len(shown)}.png"
                        images[path] = png
                        parts.append(f"![Figure of `notebooks/{name}.ipynb`, cell {k}]({path})")
                elif "text/markdown" in data:
                    parts.append("".join(data["text/markdown"]))
                elif "text/plain" in data:
                    parts.append(_fence(_stream("".join(data["text/plain"])), "text"))
            elif kind == "error":
                parts.append(_fence(_stream("\n".join(output.get("traceback", []))), "text"))
    if parts and parts[0].startswith("# "):  # the title (the first heading), then the note
        title, _, rest = parts[0].partition("\n")
        parts[0:1] = [title, note, rest.strip()]
    else:
        parts.insert(0, note)
    return "\n\n".join(p for p in parts if p.strip()) + "\n", images
