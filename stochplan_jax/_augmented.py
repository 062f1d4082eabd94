"""The augmented notation (2.7): the state $\\hat x = (x, 1)$ and its coefficients."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._custom_types import COEFFICIENTS, Scalar, evaluate, is_function
from ._problem import Stage
from ._small_products import congruence_sum
from ._small_products import matmul as mm


class Coefficients(eqx.Module):
    """A stage's coefficients at one time, with the augmented ones of (2.7) formed.

    `Ahat = [[A, c], [0, 0]]` (`c` the affine drift, zero if absent), `Bhat = [B; 0]`,
    `Qhat = [[Q, q], [q^T, rho]]`, `Shat = [S; r^T]`, `Rinv` $= R^{-1}$ (None with
    control-dependent noise, where the control weight $M(P) = R + \\Lambda(P)$ depends on
    $P$ and $R$ may be singular).
    The noise is $\\sigma(\\hat x, u) = \\sum_i x_i G_i + G_0 + \\sum_j u_j H_j$: in the
    augmented notation `G0` is the noise of the constant component. Build it with
    [`coefficients`][].
    """

    A: Float[Array, "n n"]
    B: Float[Array, "n m"]
    c: Float[Array, " n"] | None
    G: Float[Array, "n n d"]
    H: Float[Array, "m n d"] | None
    G0: Float[Array, "n d"] | None
    Q: Float[Array, "n n"]
    S: Float[Array, "n m"]
    R: Float[Array, "m m"]
    q: Float[Array, " n"]
    r: Float[Array, " m"]
    rho: Scalar
    Rinv: Float[Array, "m m"] | None
    Ahat: Float[Array, "n+1 n+1"]
    Bhat: Float[Array, "n+1 m"]
    Qhat: Float[Array, "n+1 n+1"]
    Shat: Float[Array, "n+1 m"]

    def Pi(self, P: Float[Array, "n n"]) -> Float[Array, "n n"]:
        """The Itô term $\\Pi(P)_{kl} = \\mathrm{tr}(G_k^T P G_l)$ (no factor 1/2)."""
        return congruence_sum(self.G, P)

    def noise_covariance(self, X: Float[Array, "n n"]) -> Float[Array, "n n"]:
        """$\\sum_{ij} X_{ij} G_i G_j^T$: the diffusion's contribution to $d E\\{x x^T\\}$."""
        return congruence_sum(self.G.swapaxes(0, 1), X)

    def ito_terms(self, P: Float[Array, "n n"]) -> "ItoTerms":
        """The Itô term $\\mathrm{tr}(\\sigma^T P \\sigma)$ of the HJB, expanded (notes §9).

        **Arguments:**

        - `P`: the $x$ block of $\\hat P$.

        **Returns:**

        The [`ItoTerms`][]: $\\hat\\Pi$, $\\hat\\Gamma$ and the inverse control weight.
        """
        n = P.shape[0]
        Pi = jnp.pad(self.Pi(P), ((0, 1), (0, 1)))
        if self.G0 is not None:
            cross = jnp.einsum("kac,ab,bc->k", self.G, P, self.G0)
            Pi = Pi.at[:n, n].set(cross).at[n, :n].set(cross)
            Pi = Pi.at[n, n].set(jnp.einsum("ac,ab,bc->", self.G0, P, self.G0))
        if self.H is None:
            return ItoTerms(Pi, None, self.Rinv)
        # Gamma-hat_ij = tr(Ghat_i^T P H_j), its last row from G0; Lambda_jl = tr(H_j^T P H_l)
        PH = jnp.einsum("ab,jbc->jac", P, self.H)
        Gamma = jnp.einsum("iac,jac->ij", self.G, PH)
        last = jnp.zeros((1, Gamma.shape[1]), P.dtype)
        if self.G0 is not None:
            last = jnp.einsum("ac,jac->j", self.G0, PH)[None, :]
        M = self.control_weight(P, PH)
        return ItoTerms(Pi, jnp.concatenate([Gamma, last], axis=0), jnp.linalg.inv(M))

    def control_weight(
        self, P: Float[Array, "n n"], PH: Float[Array, "m n d"] | None = None
    ) -> Float[Array, "m m"]:
        """The control weight $M(P) = R + \\Lambda(P)$, $\\Lambda(P)_{jl} =
        \\mathrm{tr}(H_j^T P H_l)$ (just $R$ without `H`).

        **Arguments:**

        - `P`: the $x$ block of $\\hat P$.
        - `PH`: the products $P H_j$, `(m, n, d)`, where they are already formed.

        **Returns:**

        $M(P)$, symmetric.
        """
        if self.H is None:
            return self.R
        PH = jnp.einsum("ab,jbc->jac", P, self.H) if PH is None else PH
        return self.R + _symmetric(jnp.einsum("kac,jac->kj", self.H, PH))

    def feedback_gain(
        self, Ph: Float[Array, "n1 n1"], ito: "ItoTerms"
    ) -> tuple[Float[Array, "n1 m"], Float[Array, "m n1"]]:
        """The feedback gain $K = M^{-1}(\\hat B^T \\hat P + \\hat S^T + \\hat\\Gamma^T)$ of
        the optimal control $u = -K \\hat x - L \\lambda$.

        **Arguments:**

        - `Ph`: $\\hat P$.
        - `ito`: the [`ItoTerms`][] at its $x$ block (from `Coefficients.ito_terms`).

        **Returns:**

        `(PB_S, K)`: $\\hat P \\hat B + \\hat S + \\hat\\Gamma$, `(n+1, m)`, and $K$.
        """
        PB_S = mm(Ph, self.Bhat) + self.Shat
        if ito.Gamma is not None:
            PB_S = PB_S + ito.Gamma
        return PB_S, mm(ito.Minv, PB_S.T)

    def multiplier_gain(
        self, Nh: Float[Array, "n1 p"], ito: "ItoTerms"
    ) -> tuple[Float[Array, "m p"], Float[Array, "m p"]]:
        """The multiplier gain $L = M^{-1} \\hat B^T \\hat N$ of the optimal control
        $u = -K \\hat x - L \\lambda$.

        **Arguments:**

        - `Nh`: $\\hat N$.
        - `ito`: the [`ItoTerms`][] at the same time (from `Coefficients.ito_terms`).

        **Returns:**

        `(BN, L)`: $\\hat B^T \\hat N$, `(m, p)` (the sweep's $\\hat N$ and $W$ rates
        need it too), and $L$.
        """
        BN = mm(self.Bhat.T, Nh)
        return BN, mm(ito.Minv, BN)


def _symmetric(X):
    return 0.5 * (X + X.T)


class ItoTerms(eqx.Module):
    """The Itô term $\\mathrm{tr}(\\sigma^T P \\sigma) = \\hat x^T \\hat\\Pi \\hat x
    + 2 \\hat x^T \\hat\\Gamma u + u^T \\Lambda u$ at one $P$.

    **Fields:**

    - `Pi`: $\\hat\\Pi(P)$, `(n+1, n+1)`, $\\mathrm{tr}(\\hat G_i^T P \\hat G_k)$ with
      $\\hat G_{n+1} = G_0$ (zero last row and column without additive noise).
    - `Gamma`: $\\hat\\Gamma(P)$, `(n+1, m)`, or None without control-dependent noise.
    - `Minv`: $M(P)^{-1} = (R + \\Lambda(P))^{-1}$ (just $R^{-1}$ without it).
    """

    Pi: Float[Array, "n1 n1"]
    Gamma: Float[Array, "n1 m"] | None
    Minv: Float[Array, "m m"]




def coefficients(stage: Stage, t: Scalar) -> Coefficients:
    """Evaluate every coefficient of `stage` at time `t` and form the augmented ones.

    **Arguments:**

    - `stage`: the stage.
    - `t`: the time.

    **Returns:**

    The [`Coefficients`][] at `t`.
    """
    values = {k: getattr(stage, k) for k in COEFFICIENTS}
    return _formed(
        {k: None if v is None else jnp.asarray(evaluate(v, t)) for k, v in values.items()}
    )


def _formed(c: dict, old: "Coefficients | None" = None) -> Coefficients:
    """The [`Coefficients`][] from the values `c` of the registry's coefficients.

    With `old`, `c` holds only the coefficients that changed: the others, and the blocks
    and the inverse that depend on them alone, are kept from `old`.
    """
    if old is not None:
        changed = set(c)
        c = {k: getattr(old, k) for k in COEFFICIENTS} | c
    else:
        changed = set(COEFFICIENTS)
    # the costs x^T Q x and u^T R u see only the symmetric parts: a Q or R changed with
    # eqx.tree_at (never rebuilt, so never checked for symmetry) is read as they are
    for k in {"Q", "R"} & changed:
        c[k] = 0.5 * (c[k] + c[k].T)
    keep = lambda *names: old is not None and not changed & set(names)  # noqa: E731
    q, rho = c["q"], c["rho"]
    return Coefficients(
        **c,
        Rinv=old.Rinv
        if keep("R", "H")
        else (jnp.linalg.inv(c["R"]) if c["H"] is None else None),
        Ahat=old.Ahat if keep("A", "c") else _drift_hat(c["A"], c["c"]),
        Bhat=old.Bhat if keep("B") else jnp.pad(c["B"], ((0, 1), (0, 0))),
        Qhat=old.Qhat
        if keep("Q", "q", "rho")
        else jnp.block([[c["Q"], q[:, None]], [q[None, :], rho[None, None]]]),
        Shat=old.Shat
        if keep("S", "r")
        else jnp.concatenate([c["S"], c["r"][None, :]], axis=0),
    )


def _drift_hat(A: Float[Array, "n n"], c: Float[Array, " n"] | None) -> Float[Array, "n+1 n+1"]:
    """$\\hat A = [[A, c], [0, 0]]$: the affine drift is the constant component's column."""
    Ahat = jnp.pad(A, ((0, 1), (0, 1)))
    return Ahat if c is None else Ahat.at[:-1, -1].set(c)


class CoefficientSource(eqx.Module):
    """The coefficients of one stage as a function of time, constant ones evaluated once.

    The constant coefficients, and the augmented blocks and the inverse of `R` that
    depend on them alone, are formed once, outside the ODE; at each time only the
    functions of time are evaluated and what depends on them re-formed. A time-varying
    `G` so leaves a constant `R` inverted once: small linear solves are a LAPACK call
    each, slow inside a loop on CPU.
    """

    stage: Stage = eqx.field(converter=lambda stage: _coefficients_only(stage))
    frozen: Coefficients | None  # None: every coefficient evaluated at each time
    varying: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def constant(self) -> bool:
        """Whether every coefficient of the stage is constant (`frozen` is then all)."""
        return self.frozen is not None and not self.varying

    def __call__(self, t: Scalar) -> Coefficients:
        if self.frozen is None:
            return coefficients(self.stage, t)
        if not self.varying:
            return self.frozen
        c = {k: jnp.asarray(evaluate(getattr(self.stage, k), t)) for k in self.varying}
        return _formed(c, self.frozen)


def _coefficients_only(stage: Stage) -> Stage:
    """`stage` without its bounds, which a source never reads: an empty `bounds` tuple
    inside an ODE's arguments breaks diffrax's `BacksolveAdjoint`, whose `eqx.tree_at`
    with a `replace_fn` passes an empty tuple's placeholder to `lax.stop_gradient`."""
    if isinstance(stage, Stage) and stage.bounds == ():
        return eqx.tree_at(lambda s: s.bounds, stage, None)
    return stage


def coefficient_source(stage: Stage) -> CoefficientSource:
    """A [`CoefficientSource`][] for `stage`."""
    varying = tuple(k for k in COEFFICIENTS if is_function(getattr(stage, k)))
    return CoefficientSource(stage, coefficients(stage, stage.t1), varying)


def hat(x: Float[Array, " n"]) -> Float[Array, " n+1"]:
    """$\\hat x = (x, 1)$."""
    return jnp.concatenate([x, jnp.ones((1,), x.dtype)])


def hat_output(C: Float[Array, "p n"], target: Float[Array, " p"]) -> Float[Array, "p n+1"]:
    """$\\hat C(\\alpha) = [C, -\\alpha]$, so that $\\hat C(\\alpha) \\hat x = C x - \\alpha$."""
    return jnp.concatenate([C, -target[:, None]], axis=1)
