"""The augmented notation (2.7): the state $\\hat x = (x, 1)$ and its coefficients."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._custom_types import Scalar, evaluate, is_function
from ._problem import Stage


class Coefficients(eqx.Module):
    """A stage's coefficients at one time, with the augmented ones of (2.7) formed.

    `Ahat = [[A, 0], [0, 0]]`, `Bhat = [B; 0]`, `Qhat = [[Q, q], [q^T, rho]]`,
    `Shat = [S; r^T]`, `Rinv` $= R^{-1}$; `G` acts on the first `n` components only.
    Build it with [`coefficients`][].
    """

    A: Float[Array, "n n"]
    B: Float[Array, "n m"]
    G: Float[Array, "n n d"]
    Q: Float[Array, "n n"]
    S: Float[Array, "n m"]
    R: Float[Array, "m m"]
    q: Float[Array, " n"]
    r: Float[Array, " m"]
    rho: Scalar
    Rinv: Float[Array, "m m"]
    Ahat: Float[Array, "n+1 n+1"]
    Bhat: Float[Array, "n+1 m"]
    Qhat: Float[Array, "n+1 n+1"]
    Shat: Float[Array, "n+1 m"]

    def Pi(self, P: Float[Array, "n n"]) -> Float[Array, "n n"]:
        """The Itô term $\\Pi(P)_{kl} = \\mathrm{tr}(G_k^T P G_l)$ (no factor 1/2)."""
        return jnp.einsum("kac,ab,lbc->kl", self.G, P, self.G)

    def noise_covariance(self, X: Float[Array, "n n"]) -> Float[Array, "n n"]:
        """$\\sum_{ij} X_{ij} G_i G_j^T$: the diffusion's contribution to $d E\\{x x^T\\}$."""
        return jnp.einsum("ij,iac,jbc->ab", X, self.G, self.G)


_NAMES = ("A", "B", "G", "Q", "S", "R", "q", "r", "rho")


def coefficients(stage: Stage, t: Scalar) -> Coefficients:
    """Evaluate every coefficient of `stage` at time `t` and form the augmented ones.

    **Arguments:**

    - `stage`: the stage.
    - `t`: the time.

    **Returns:**

    The [`Coefficients`][] at `t`.
    """
    A, B, G, Q, S, R, q, r, rho = (jnp.asarray(evaluate(getattr(stage, k), t)) for k in _NAMES)
    Qhat = jnp.block([[Q, q[:, None]], [q[None, :], rho[None, None]]])
    return Coefficients(
        A,
        B,
        G,
        Q,
        S,
        R,
        q,
        r,
        rho,
        Rinv=jnp.linalg.inv(R),
        Ahat=jnp.pad(A, ((0, 1), (0, 1))),
        Bhat=jnp.pad(B, ((0, 1), (0, 0))),
        Qhat=Qhat,
        Shat=jnp.concatenate([S, r[None, :]], axis=0),
    )


class CoefficientSource(eqx.Module):
    """The coefficients of one stage as a function of time, evaluated once if constant.

    A stage whose coefficients are all constant arrays is evaluated (and `R` inverted)
    once, outside the ODE, so that every right-hand-side evaluation is matrix products
    only: small linear solves are a LAPACK call each, slow inside a loop on CPU.
    """

    stage: Stage
    frozen: Coefficients | None

    def __call__(self, t: Scalar) -> Coefficients:
        return self.frozen if self.frozen is not None else coefficients(self.stage, t)


def coefficient_source(stage: Stage) -> CoefficientSource:
    """A [`CoefficientSource`][] for `stage`."""
    constant = not any(is_function(getattr(stage, k)) for k in _NAMES)
    return CoefficientSource(stage, coefficients(stage, stage.t1) if constant else None)


def hat(x: Float[Array, " n"]) -> Float[Array, " n+1"]:
    """$\\hat x = (x, 1)$."""
    return jnp.concatenate([x, jnp.ones((1,), x.dtype)])


def hat_output(C: Float[Array, "p n"], target: Float[Array, " p"]) -> Float[Array, "p n+1"]:
    """$\\hat C(\\alpha) = [C, -\\alpha]$, so that $\\hat C(\\alpha) \\hat x = C x - \\alpha$."""
    return jnp.concatenate([C, -target[:, None]], axis=1)
