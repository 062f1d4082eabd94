"""Run one Monte Carlo configuration and write its statistics as JSON (for the tests).

Usage: python mc_run.py OUT.json [--devices K] [--chunk C] [--process I --of P --port N]

`XLA_FLAGS=--xla_force_host_platform_device_count=D` gives D CPU devices; with
`--process`, this is process I of a P-process `jax.distributed` run on localhost.
"""

import argparse
import json

import jax

parser = argparse.ArgumentParser()
parser.add_argument("out")
parser.add_argument("--devices", type=int, default=None)
parser.add_argument("--chunk", type=int, default=None)
parser.add_argument("--process", type=int, default=None)
parser.add_argument("--of", type=int, default=1)
parser.add_argument("--port", type=int, default=12355)
args = parser.parse_args()

jax.config.update("jax_enable_x64", True)
if args.process is not None:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        f"localhost:{args.port}", num_processes=args.of, process_id=args.process
    )

import numpy as np  # noqa: E402

import stochplan_jax as sp  # noqa: E402

plan = sp.solve(sp.examples.robot())
devices = jax.devices() if args.devices is None else jax.devices()[: args.devices]
mc = sp.monte_carlo(
    plan,
    jax.random.key(3),
    n_paths=20000,
    dt=0.05,
    chunk=args.chunk,
    devices=devices,
    functionals={"vmax": sp.RunningMaximum(lambda t, x: x[1])},
)
if jax.process_index() == 0:
    leaves = {
        "mean": mc.mean,
        "cov": mc.cov,
        "mean_stderr": mc.mean_stderr,
        "var_stderr": mc.var_stderr,
        "cost": mc.cost_mean,
        "cost_stderr": mc.cost_stderr,
        "vmax": mc.functionals["vmax"][0],
    }
    out = {k: np.asarray(v).tolist() for k, v in leaves.items()}
    out["devices"] = len(devices)
    out["processes"] = jax.process_count()
    out["chunks"] = mc.chunks
    with open(args.out, "w") as f:
        json.dump(out, f)
