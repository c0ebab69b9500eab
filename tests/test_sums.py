"""_sums.segmented_cumsum against exact sums (math.fsum over each prefix of each segment).

The claim (its docstring): off by a few eps of the segment's magnitude, where one running sum
is off by up to k·eps for a segment of k elements; restarts are exact (nothing leaks from one
segment into the next). Measured: at most 1.4 eps·Σ|x| here, float32 and float64; the bound
asserted is 4 eps·Σ|x| (Σ over the segment up to the element), which a plain running sum
exceeds on the small-after-large cases by orders of magnitude.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgranular._sums import segmented_cumsum

BOUND = 4.0  # in units of eps · Σ|x| over the segment so far


def exact_and_scale(x, starts):
    """fsum of each prefix of each segment, and Σ|x| over the same prefix (float64)."""
    x = np.asarray(x, np.float64)
    out, scale = np.empty_like(x), np.empty_like(x)
    s = 0
    for i in range(x.size):
        if starts[i]:
            s = i
        out[i] = math.fsum(x[s:i + 1])
        scale[i] = math.fsum(np.abs(x[s:i + 1]))
    return out, scale


def error_in_eps(f, x, starts, dtype):
    """max over elements of |f − exact| / (eps · Σ|x|), with x rounded to dtype first."""
    xd = np.asarray(x, dtype)
    got = np.asarray(f(jnp.asarray(xd), jnp.asarray(starts)), np.float64)
    ref, scale = exact_and_scale(xd, starts)
    return float(np.max(np.abs(got - ref) / (np.finfo(dtype).eps * np.maximum(scale, 1e-300))))


def running_sum(x, starts):
    """The plain segmented running sum (what the claim compares against)."""
    def step(acc, xs):
        xi, st = xs
        acc = jnp.where(st, xi, acc + xi)
        return acc, acc

    return jax.lax.scan(step, jnp.zeros((), x.dtype), (x, starts))[1]


def cases():
    rng = np.random.default_rng(0)
    n = 1025  # not a power of two: the chunks are padded
    random_x = rng.choice([-1.0, 1.0], n) * rng.lognormal(0.0, 3.0, n)
    random_starts = rng.random(n) < 0.01
    # one large element then many that a running sum drops (each below half an ulp of it)
    drops = np.concatenate([[1.0], np.full(n - 1, 5e-8)])
    drops64 = np.concatenate([[1.0], np.full(n - 1, 5e-17)])
    # a huge segment followed by a small one: restarts must not carry its round-off over
    restart_x = np.concatenate([rng.uniform(0, 1e6, 500), rng.uniform(0, 1e-3, n - 500)])
    restart_starts = np.zeros(n, bool)
    restart_starts[500] = True
    none = np.zeros(n, bool)
    every = np.ones(n, bool)
    return {
        "random": (random_x, random_starts, None),
        "small after large, float32": (drops, none, np.float32),
        "small after large, float64": (drops64, none, np.float64),
        "restart after a huge segment": (restart_x, restart_starts, None),
        "every element a start": (random_x, every, None),
    }


CASES = cases()


@pytest.mark.parametrize("name, dtype", [
    (name, dtype) for name, (_, _, only) in CASES.items() for dtype in (np.float32, np.float64)
    if only in (None, dtype)])
def test_within_a_few_eps_of_the_exact_segment_sums(name, dtype):
    x, starts, _ = CASES[name]
    err = error_in_eps(jax.jit(segmented_cumsum), x, starts, dtype)
    assert err <= BOUND, err


@pytest.mark.parametrize("name, dtype", [("small after large, float32", np.float32),
                                         ("small after large, float64", np.float64)])
def test_a_plain_running_sum_fails_the_bound(name, dtype):
    # the cases are adversarial: the test above could fail
    x, starts, _ = CASES[name]
    assert error_in_eps(jax.jit(running_sum), x, starts, dtype) > 10 * BOUND


def test_every_start_gives_x_itself():
    x, _, _ = CASES["random"]
    got = jax.jit(segmented_cumsum)(jnp.asarray(x), jnp.ones(x.size, bool))
    np.testing.assert_array_equal(np.asarray(got), x)
