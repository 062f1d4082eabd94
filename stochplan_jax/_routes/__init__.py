"""Route optimisation over a layered graph of candidate waypoints (the paper's Sec. 5).

See `docs/architecture.md` for what lives where in this folder.
"""
