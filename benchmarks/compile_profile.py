"""Where the test suite's time goes: XLA compilation and tracing per test and per program.

A pytest plugin and its report. Run the suite with the plugin loaded (each xdist worker
writes one JSON file), then summarise:

    PYTHONPATH=benchmarks python -m pytest -p compile_profile
    python benchmarks/compile_profile.py [--top 30] [--program 'jit(_solve)']

The plugin listens to JAX's compile-time events (`jax.monitoring`): the backend
(XLA) compile, the jaxpr trace and the lowering to MLIR, each with the name of the
jitted function, and attributes them to the test that was running. Nothing in the
library is changed. Set `COMPILE_PROFILE_DIR` to write elsewhere than
`.compile-profile/`.
"""

import argparse
import collections
import json
import os
import time
from pathlib import Path

DIR = Path(os.environ.get("COMPILE_PROFILE_DIR", ".compile-profile"))
EVENTS = {
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
}

_current = ["<collection>"]
_events: dict = collections.defaultdict(list)
_wall: dict = {}


def _listen(event, duration, **kwargs):
    kind = EVENTS.get(event)
    if kind is not None:
        _events[_current[0]].append((kind, str(kwargs.get("fun_name", "?")), duration))


def pytest_configure(config):
    """Register the listener (once per process); the controlling process first removes
    the files of an earlier run (whose workers may have been more)."""
    import jax

    if "PYTEST_XDIST_WORKER" not in os.environ:
        for old in DIR.glob("*.json"):
            old.unlink()

    jax.monitoring.register_event_duration_secs_listener(_listen)


def pytest_runtest_protocol(item, nextitem):
    """Attribute events to the running test; time it (setup, call and teardown)."""
    _current[0] = item.nodeid
    _wall[item.nodeid] = -time.perf_counter()


def pytest_runtest_logfinish(nodeid, location):
    """The test's wall time, its setup and teardown included (xdist's controlling
    process, which runs no test, only relays this hook)."""
    if nodeid in _wall:
        _wall[nodeid] += time.perf_counter()
    _current[0] = "<between tests>"


def pytest_sessionfinish(session):
    """One JSON file per process: `{"events": {test: [[kind, fun, s]]}, "wall": {test: s}}`."""
    DIR.mkdir(exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(DIR / f"{worker}.json", "w") as f:
        json.dump({"events": _events, "wall": _wall}, f)


def report(directory: Path, top: int, programs: list[str]) -> None:
    """Print the totals, the costliest programs and tests, and the tests of `programs`.

    **Arguments:**

    - `directory`: where the plugin wrote its files.
    - `top`: how many programs and tests to list.
    - `programs`: jitted-function names (e.g. `"jit(_solve)"`) to break down per test.
    """
    wall, kinds = {}, collections.Counter()
    seconds, count = collections.Counter(), collections.Counter()
    per_test = collections.defaultdict(collections.Counter)
    by_program = collections.defaultdict(collections.Counter)
    files = sorted(directory.glob("*.json"))
    if not files:
        raise SystemExit(f"no profile in {directory}: run pytest with -p compile_profile first")
    for path in files:
        data = json.loads(path.read_text())
        wall.update(data["wall"])
        for test, events in data["events"].items():
            for kind, fun, s in events:
                kinds[kind] += s
                per_test[test][kind] += s
                if kind == "compile":
                    seconds[fun] += s
                    count[fun] += 1
                    by_program[fun][test] += s
    print(f"{len(files)} processes, {len(wall)} tests, {sum(wall.values()):.0f} s of test time")
    print("  " + ", ".join(f"{k} {v:.0f} s" for k, v in kinds.most_common()))
    print(f"\nXLA compile time by program (top {top}): seconds, programs, name")
    for fun, s in seconds.most_common(top):
        print(f"  {s:7.1f} {count[fun]:5d}  {fun}")
    print(f"\ntests by wall time (top {top}): wall, compile, trace, name")
    for test, s in sorted(wall.items(), key=lambda kv: -kv[1])[:top]:
        c = per_test[test]
        print(f"  {s:6.1f} {c['compile']:6.1f} {c['trace']:5.1f}  {test}")
    for fun in programs:
        print(f"\n{fun}: compile seconds per test")
        for test, s in by_program[fun].most_common(top):
            print(f"  {s:6.1f}  {test}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=DIR)
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--program", action="append", default=[])
    args = parser.parse_args()
    report(args.dir, args.top, args.program)
