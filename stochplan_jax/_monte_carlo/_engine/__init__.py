"""The Monte Carlo engines: the contract (`base.py`) and one module per engine."""
