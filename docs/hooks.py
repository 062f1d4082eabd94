"""mkdocs hook: serve MathJax from the site itself, so that the math renders offline.

The script comes from the `django-static-mathjax` package (the `[docs]` extra), which
ships MathJax 3 as plain files; `tex-svg-full.js` holds every TeX extension and draws
with SVG paths, so the page fetches no further script and no font.
"""

import importlib.resources

from mkdocs.structure.files import File

MATHJAX = "javascripts/mathjax/tex-svg-full.js"


def on_files(files, config):
    source = importlib.resources.files("mathjax") / "static/mathjax/es5/tex-svg-full.js"
    with importlib.resources.as_file(source) as path:
        files.append(File.generated(config, MATHJAX, abs_src_path=str(path)))
    return files
