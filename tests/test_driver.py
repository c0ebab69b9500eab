"""The generic driver: the time grid is data (no recompilation per dt), padding is inert,
memory models are strategies, and checkpointed gradients stay O(sqrt(K) n)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jgranular as jg
from jgranular import _simulate
from jgranular._adhesion import Adhesion
from jgranular._models import MEMORIES, REGISTRY, as_memory

F = jg.SwitchingForce(0.5, 1.0)


def _fresh():
    _simulate._CAPACITY.clear()
    _simulate._run.clear_cache()


def test_changing_dt_t_final_and_save_at_reuses_the_compiled_program():
    _fresh()
    s = jg.two_blocks(40)
    jg.simulate(s, F, 3.0, 1e-2, save_at=[1.0, 2.0, 3.0])
    assert _simulate._run._cache_size() == 1
    # steps 150..600 and 2..5 frames: within REUSE of the first capacity
    for dt, t_final, save_at in [(2e-2, 3.0, [3.0]), (5e-3, 2.5, [0.5, 1.0, 2.5]),
                                 (1.5e-2, 3.0, [0.1, 0.2, 3.0])]:
        jg.simulate(s, F, t_final, dt, save_at=save_at)
    assert _simulate._run._cache_size() == 1


@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
@pytest.mark.parametrize("save_at", [None, [0.3, 1.0, 2.05, 3.0]])
@pytest.mark.slow
def test_padding_to_another_capacity_changes_no_bit(memory, save_at):
    s = jg.two_blocks(30, lengths=(1.0, 0.6))
    _fresh()
    a = jg.simulate(s, F, 3.0, 0.01, save_at=save_at, memory=memory)
    # a larger capacity compiled first for the same call structure is reused for this grid
    _fresh()
    jg.simulate(s, F, 3.0, 0.002, save_at=save_at, memory=memory)
    b = jg.simulate(s, F, 3.0, 0.01, save_at=save_at, memory=memory)
    assert a.X.shape == b.X.shape
    for name in ("t", "X", "U", "U_free", "Gamma"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_layout_buckets_and_reuse():
    _fresh()
    key = ("k",)
    chunk, n, frames, remat = _simulate._layout(3000, 4, False, None, key)
    assert (chunk, n * chunk, frames, remat) == (8, 4096, 4, False)
    # a smaller grid reuses the capacity, a much smaller one does not
    assert _simulate._layout(700, 3, False, None, key)[1] * 8 == 4096
    assert _simulate._layout(100, 3, False, None, key)[1] * 8 == 128
    # checkpointing: chunks of about sqrt(capacity)
    chunk, n, _, remat = _simulate._layout(10_000, 2, False, True, ("c",))
    assert remat and chunk == 128 and chunk * n == 16384
    # every-step runs: frames follow the steps, and only their own bucket is reused
    chunk, n, frames, _ = _simulate._layout(300, 301, True, None, ("e",))
    assert frames == chunk * n + 1 == 513
    assert _simulate._layout(100, 101, True, None, ("e",))[1] * 8 == 128


def _grad_temp_bytes(K):
    s = jg.two_blocks(200)

    def loss(alpha):
        X = jg.simulate(s, jg.SwitchingForce(alpha, 1.0), 1.0, 1.0 / K, save_at=[0.5, 1.0],
                        checkpoint=True, outputs=("X",)).X
        return jnp.sum(X ** 2)

    return jax.jit(jax.grad(loss)).lower(0.5).compile().memory_analysis().temp_size_in_bytes


def test_checkpointed_gradient_memory_grows_like_sqrt_K():
    # XLA's buffer assignment is deterministic; sqrt(10) = 3.2 would be the ideal growth
    ratio = _grad_temp_bytes(100_000) / _grad_temp_bytes(10_000)
    assert ratio <= 4.0, ratio


def test_memory_models_are_strategies():
    assert MEMORIES == tuple(REGISTRY)
    assert isinstance(as_memory("adhesion"), Adhesion)
    m = Adhesion()
    assert as_memory(m) is m
    s = jg.two_blocks(20)
    a = jg.simulate(s, F, 1.0, 0.1, memory="adhesion")
    b = jg.simulate(s, F, 1.0, 0.1, memory=Adhesion())
    np.testing.assert_array_equal(a.X, b.X)
    with pytest.raises(ValueError, match="memory must be one of"):
        jg.simulate(s, F, 1.0, 0.1, memory="sticky")
    with pytest.raises(ValueError, match="memory must be one of"):
        jg.simulate(s, F, 1.0, 0.1, memory=Adhesion)  # the class, not an instance


def test_forces_follow_the_protocol():
    for force in (F, jg.ZeroForce(), jg.FunctionForce(lambda t, x, p: p * x, 1.0)):
        assert isinstance(force, jg.Force)
        leaves, tree = jax.tree_util.tree_flatten(force)
        again = jax.tree_util.tree_unflatten(tree, leaves)
        assert type(again) is type(force)
        force.check(jnp.float32, "eager")
    with pytest.raises(TypeError, match="force.alpha has dtype"):
        jg.SwitchingForce(np.float32(0.5), 1.0).check(np.dtype(np.float64), "eager")
    with pytest.raises(ValueError, match=r"force.params\['k'\] must be not NaN"):
        jg.FunctionForce(lambda t, x, p: x, {"k": np.nan}).check(np.float64, "eager")
