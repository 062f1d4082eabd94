"""One measurement in a fresh Python process, on the library at a given checkout."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def run_json(root: Path, code: str) -> dict:
    """Run `code` in a new interpreter that imports `stochplan_jax` from `root`.

    **Arguments:**

    - `root`: the checkout whose library the process imports (set as `PYTHONPATH`).
    - `code`: Python source whose last line of output is one JSON object.

    **Returns:**

    That object.
    """
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env=dict(os.environ, PYTHONPATH=str(root)),
        capture_output=True,
        text=True,
        check=True,
        cwd=tempfile.gettempdir(),  # not the repository: PYTHONPATH decides the library
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])
