"""The augmented notation (2.7): the state $\\hat x = (x, 1)$ and its coefficients."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._custom_types import Scalar, evaluate
from ._problem import Stage


class Coefficients(eqx.Module):
    """A stage's coefficients at one time, in the augmented notation (2.7).

    `Ahat = [[A, 0], [0, 0]]`, `Bhat = [B; 0]`, `Qhat = [[Q, q], [q^T, rho]]`,
    `Shat = [S; r^T]`; `G` acts on the first `n` components only.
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

    @property
    def Ahat(self) -> Float[Array, "n+1 n+1"]:
        return jnp.pad(self.A, ((0, 1), (0, 1)))

    @property
    def Bhat(self) -> Float[Array, "n+1 m"]:
        return jnp.pad(self.B, ((0, 1), (0, 0)))

    @property
    def Qhat(self) -> Float[Array, "n+1 n+1"]:
        top = jnp.concatenate([self.Q, self.q[:, None]], axis=1)
        bottom = jnp.concatenate([self.q, self.rho[None]])[None, :]
        return jnp.concatenate([top, bottom], axis=0)

    @property
    def Shat(self) -> Float[Array, "n+1 m"]:
        return jnp.concatenate([self.S, self.r[None, :]], axis=0)

    def Pi(self, P: Float[Array, "n n"]) -> Float[Array, "n n"]:
        """The Itô term $\\Pi(P)_{kl} = \\mathrm{tr}(G_k^T P G_l)$ (no factor 1/2)."""
        return jnp.einsum("kac,ab,lbc->kl", self.G, P, self.G)

    def noise_covariance(self, X: Float[Array, "n n"]) -> Float[Array, "n n"]:
        """$\\sum_{ij} X_{ij} G_i G_j^T$: the diffusion's contribution to $d E\\{x x^T\\}$."""
        return jnp.einsum("ij,iac,jbc->ab", X, self.G, self.G)


def coefficients(stage: Stage, t: Scalar) -> Coefficients:
    """Evaluate every coefficient of `stage` at time `t`."""
    names = ("A", "B", "G", "Q", "S", "R", "q", "r", "rho")
    return Coefficients(*(jnp.asarray(evaluate(getattr(stage, k), t)) for k in names))


def hat(x: Float[Array, " n"]) -> Float[Array, " n+1"]:
    """$\\hat x = (x, 1)$."""
    return jnp.concatenate([x, jnp.ones((1,), x.dtype)])


def hat_output(C: Float[Array, "p n"], target: Float[Array, " p"]) -> Float[Array, "p n+1"]:
    """$\\hat C(\\alpha) = [C, -\\alpha]$, so that $\\hat C(\\alpha) \\hat x = C x - \\alpha$."""
    return jnp.concatenate([C, -target[:, None]], axis=1)
