"""Products of small matrices, written out so that XLA fuses them.

On XLA:CPU every `dot` is a call of its own, and inside the sweep's and the moments'
while loops a step is a few dozen such calls on matrices of a few rows: the time goes
to the calls, not the arithmetic. A product with a short inner dimension written as a
sum of outer products (a multiply-add per term) is elementwise work, which XLA fuses
with its neighbours into one loop; under `vmap` it stays elementwise over the batch,
where a batched `dot` of small matrices runs far below peak. See benchmarks/README.md
("Small products").
"""

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

# the most multiply-adds (rows x inner dimension x columns) of a product written out
# term by term; larger products are dots, which then cost more than their call
UNROLL = 512


def matmul(a: Float[Array, "r k"], b: Float[Array, "k ..."]) -> Float[Array, "r ..."]:
    """`a @ b` for a 2-D `a` and a 1-D or 2-D `b`.

    **Arguments:**

    - `a`: `(r, k)`.
    - `b`: `(k,)` or `(k, c)`.

    **Returns:**

    `a @ b`: written out as `k` multiply-adds if it takes at most `UNROLL` of them,
    else a `dot`.
    """
    if not _small(a.shape, b.shape):
        return a @ b
    return _written_out(a, b)


@jax.custom_jvp
def _written_out(a, b):
    """`a @ b` as `k` multiply-adds of a column of `a` by a row of `b`."""
    k = a.shape[1]
    vector = b.ndim == 1
    cols = jax.lax.split(a, (1,) * k, axis=1)
    rows = jax.lax.split(b[:, None] if vector else b, (1,) * k, axis=0)
    out = cols[0] * rows[0]
    for col, row in zip(cols[1:], rows[1:], strict=True):
        out = out + col * row
    return out[:, 0] if vector else out


@functools.partial(_written_out.defjvp, symbolic_zeros=True)
def _written_out_jvp(primals, tangents):
    # The derivative as products of one multiply and one sum each (`_multiply_sum`),
    # whose transposes, in a gradient's backward pass, are the same form: one fusion
    # per product. Dots there cost a call each (the robot's gradient: 18.6-26.6 ms
    # against 12.2-12.7 ms), and the k multiply-adds differentiated term by term
    # transpose into k sums each and take 1.3-1.7 times as long to compile. See
    # benchmarks/README.md, "Small products" and "Gradients, short runs and the Monte
    # Carlo kernels".
    a, b = primals
    da, db = tangents
    out = _written_out(a, b)
    terms = [
        _multiply_sum(x, y) for x, y in ((da, b), (a, db)) if not _is_zero(x) and not _is_zero(y)
    ]
    if not terms:
        return out, jnp.zeros_like(out)
    return out, terms[0] if len(terms) == 1 else terms[0] + terms[1]


def _multiply_sum(a: Float[Array, "r k"], b: Float[Array, "k ..."]) -> Float[Array, "r ..."]:
    """`a @ b` as one broadcast multiply and one sum over `k`: XLA makes it one reduction
    fusion, and its transpose (a gradient's backward pass) is the same form. Under
    `vmap` a batched sum runs far slower than the written-out multiply-adds, so this
    form is kept to derivatives."""
    if b.ndim == 1:
        return jnp.sum(a * b[None, :], axis=1)
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def _is_zero(x) -> bool:
    return isinstance(x, jax.custom_derivatives.SymbolicZero)


def congruence_sum(G: Float[Array, "k n d"], P: Float[Array, "n n"]) -> Float[Array, "k k"]:
    """$\\Pi(P)_{kl} = \\mathrm{tr}(G_k^T P G_l) = \\sum_c (G_{:,:,c} P G_{:,:,c}^T)_{kl}$.

    **Arguments:**

    - `G`: `(k, n, d)`, the matrices $G_k$ of shape `(n, d)` stacked.
    - `P`: `(n, n)`.

    **Returns:**

    The `(k, k)` matrix: as `2 d` small products (`matmul`) for a small `d` and `n`,
    else an einsum.
    """
    k, n, d = G.shape
    if d > 4 or not _small((k, n), (n, n)):
        return jnp.einsum("kac,ab,lbc->kl", G, P, G)
    out = None
    for c in range(d):
        Gc = G[:, :, c]
        term = matmul(matmul(Gc, P), Gc.T)
        out = term if out is None else out + term
    return out


def _small(a_shape: tuple, b_shape: tuple) -> bool:
    """Whether `a @ b` is written out: at most `UNROLL` multiply-adds, none empty."""
    r, k = a_shape
    c = b_shape[1] if len(b_shape) == 2 else 1
    return 0 < r * k * c <= UNROLL
