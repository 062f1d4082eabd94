"""Monte Carlo simulation of a plan's policy: engines, layout, statistics, checkpoints.

See `docs/architecture.md` for what lives where in this folder.
"""
