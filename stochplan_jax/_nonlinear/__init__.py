"""Nonlinear SDEs by successive linearisation (iterative stochastic LQ, notes §10): the
model, the nominal trajectory on a grid of knots, the deviation problem around it, and
the iteration."""
