"""What a cheaper generator would buy the Monte Carlo normals on XLA:CPU (a cost probe).

Issue 16 asks for 4.5e7 path-steps/s on one device, and the float32 threefry normals
bound the kernel. This script times, in one jitted scan of `STEPS` steps over `PATHS`
paths with two normals per path-step (the robot's `d = 2`), the draws alone:

- `jax.random.normal` in float32 (threefry, the library's default) and its raw bits;
- Philox4x32-10 (Salmon et al., SC'11) written in `jax.numpy` on 32-bit words, its raw
  bits, and float32 normals from them by Box-Muller and by the inverse error function.

The Philox rounds are checked first against two known-answer vectors of the Random123
distribution (counter and key all zeros, and all ones), so the timed code is the real
generator. It is a probe, not a library generator: nothing here tests its statistics.

    python benchmarks/generators.py
"""

import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

PATHS = 65536
STEPS = 200
_M0, _M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
_W0, _W1 = np.uint32(0x9E3779B9), np.uint32(0xBB67AE85)
# Random123 kat_vectors: philox4x32 10, counter and key all zeros, and all ones
KNOWN_ANSWERS = {
    0x00000000: (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8),
    0xFFFFFFFF: (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD),
}


def _mulhilo(a, m):
    product = a.astype(jnp.uint64) * m
    return (product >> 32).astype(jnp.uint32), product.astype(jnp.uint32)


def philox(counter, key):
    """Philox4x32-10: four 32-bit words of `counter` (arrays) under two of `key`."""
    c0, c1, c2, c3 = counter
    k0, k1 = key
    for r in range(10):
        if r:
            k0, k1 = k0 + _W0, k1 + _W1
        hi0, lo0 = _mulhilo(c0, _M0)
        hi1, lo1 = _mulhilo(c2, _M1)
        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0
    return c0, c1, c2, c3


def _uniform(bits):
    """float32 in (0, 1) from the top 24 bits."""
    return (bits >> 8).astype(jnp.float32) * np.float32(2**-24) + np.float32(2**-25)


def _philox_words(step, key):
    i = jnp.arange(PATHS // 2, dtype=jnp.uint32)  # 4 words per counter: 2 path-steps
    zero = jnp.zeros_like(i)
    return philox((i, jnp.full_like(i, step), zero, zero), key)


def philox_bits(step, key):
    return jnp.stack(_philox_words(step, key))


def philox_box_muller(step, key):
    u = [_uniform(w) for w in _philox_words(step, key)]
    z = []
    for a, b in ((u[0], u[1]), (u[2], u[3])):
        r, theta = jnp.sqrt(-2 * jnp.log(a)), np.float32(2 * np.pi) * b
        z += [r * jnp.cos(theta), r * jnp.sin(theta)]
    return jnp.stack(z)


def philox_erf_inv(step, key):
    u = jnp.stack([_uniform(w) for w in _philox_words(step, key)])
    return np.float32(np.sqrt(2)) * jax.lax.erf_inv(2 * u - 1)


def threefry_normal(step, key):
    return jax.random.normal(jax.random.fold_in(key, step), (2, PATHS), jnp.float32)


def threefry_bits(step, key):
    return jax.random.bits(jax.random.fold_in(key, step), (2, PATHS), jnp.uint32)


def rate(draw, key) -> float:
    """Path-steps per second of `draw` (2 normals or 2 words per path-step), in a scan
    whose carry sums the draws (so that none is optimised away)."""

    def body(total, step):
        return total + jnp.sum(draw(step.astype(jnp.uint32), key).astype(jnp.float64)), None

    run = jax.jit(lambda: jax.lax.scan(body, 0.0, jnp.arange(STEPS))[0])
    run().block_until_ready()
    times = []
    for _ in range(3):
        start = time.perf_counter()
        run().block_until_ready()
        times.append(time.perf_counter() - start)
    return PATHS * STEPS / min(times)


def main():
    for word, expected in KNOWN_ANSWERS.items():
        w = jnp.full((1,), word, jnp.uint32)
        got = tuple(int(x[0]) for x in philox((w, w, w, w), (w[0], w[0])))
        assert got == expected, (hex(word), [hex(x) for x in got])
    print(f"Philox4x32-10 known answers: ok. {PATHS} paths x {STEPS} steps, jax {jax.__version__}")
    print("\n| draw (2 per path-step) | path-steps/s |\n|---|---|")
    threefry, philox_key = jax.random.key(0), (jnp.uint32(123), jnp.uint32(456))
    for name, draw, key in [
        ("threefry float32 normals (the default)", threefry_normal, threefry),
        ("threefry bits", threefry_bits, threefry),
        ("Philox4x32-10 bits", philox_bits, philox_key),
        ("Philox4x32-10, Box-Muller float32 normals", philox_box_muller, philox_key),
        ("Philox4x32-10, inverse-erf float32 normals", philox_erf_inv, philox_key),
    ]:
        print(f"| {name} | {rate(draw, key):.3g} |")


if __name__ == "__main__":
    main()
