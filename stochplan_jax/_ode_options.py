"""The diffrax options of every ODE solve: the sweep, the moments and the route sweeps."""

import diffrax as dfx
import equinox as eqx


class ODEOptions(eqx.Module):
    """How the library's ODEs are integrated: the arguments given to `diffrax.diffeqsolve`.

    The defaults are [`stochplan_jax.solve`][]'s, written here once: every entry point
    that takes these options as keyword arguments uses `ODEOptions.<field>` as its
    default, so that the route searches, the moments and `solve` agree.

    **Fields:**

    - `solver`: the diffrax solver; default `diffrax.Dopri8()`.
    - `stepsize_controller`: default `diffrax.PIDController(rtol=1e-12, atol=1e-12)`.
    - `adjoint`: default `diffrax.RecursiveCheckpointAdjoint()`.
    - `dt0`: the initial step's magnitude in $t$, or None to let the controller choose.
    - `max_steps`: the most steps per solve (default 4096).
    - `dense`: keep the dense solution of the sweep (the moments ignore it).
    - `dense_steps`: the length of the sweep's dense buffer (diffrax sizes it by the
      solve's `max_steps`), or None for `max_steps`. [`stochplan_jax.solve`][] sets it:
      a stage that fills a shorter buffer is reported, not raised, and the solve is
      run again with a longer one (see `_dense_buffer.py`).
    - `throw`: raise on a failed solve (and, in the sweep, a singular Gramian); with
      False the failure is reported in a `RESULTS` code.
    """

    solver: dfx.AbstractSolver = dfx.Dopri8()
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(
        rtol=1e-12, atol=1e-12
    )
    adjoint: dfx.AbstractAdjoint = dfx.RecursiveCheckpointAdjoint()
    dt0: float | None = None
    # Python structure: these choose what is traced, so they are static
    max_steps: int | None = eqx.field(static=True, default=4096)
    dense: bool = eqx.field(static=True, default=True)
    dense_steps: int | None = eqx.field(static=True, default=None)
    throw: bool = eqx.field(static=True, default=True)
