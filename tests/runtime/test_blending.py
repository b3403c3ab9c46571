"""Golden values of the blend weights and the two merge rules."""

import math

import numpy as np
import pytest

from eventvla.runtime.blending import ActionBuffer, blend, blend_weights, merge_chunk


def _formula(n, beta):
    return np.array([(math.exp(-beta * k / (n - 1)) - math.exp(-beta)) / (1 - math.exp(-beta))
                     for k in range(n)])


@pytest.mark.parametrize("n,beta,golden", [
    (2, 1.2, [1.0, 0.0]),
    (3, 1.2, [1.0, 0.3543436937742045, 0.0]),
    (5, 1.2, [1.0, 0.6291075664563349, 0.3543436937742045, 0.15079361050621073, 0.0]),
    (4, 3.0, [1.0, 0.3347590442251781, 0.09003057317038046, 0.0]),
])
def test_blend_weights_golden(n, beta, golden):
    np.testing.assert_allclose(blend_weights(n, beta), golden, rtol=0, atol=1e-15)


@pytest.mark.parametrize("n", [2, 7, 27, 45])
@pytest.mark.parametrize("beta", [0.3, 1.2, 5.0])
def test_blend_weights_equal_formula_start_at_one_end_at_zero_and_decrease(n, beta):
    w = blend_weights(n, beta)
    np.testing.assert_allclose(w, _formula(n, beta), rtol=0, atol=1e-12)
    assert w[0] == 1.0 and w[-1] == 0.0
    assert np.all(np.diff(w) < 0)


def test_blend_weights_small_and_invalid():
    assert blend_weights(0).shape == (0,)
    assert blend_weights(1).tolist() == [0.0]
    with pytest.raises(ValueError, match="beta"):
        blend_weights(5, beta=0.0)
    with pytest.raises(ValueError, match="overlap"):
        blend_weights(-1)


def test_blend_is_old_at_start_new_at_end():
    old, new = np.zeros((6, 4)), np.ones((6, 4))
    out = blend(old, new, beta=1.2)
    np.testing.assert_allclose(out[:, 0], 1 - blend_weights(6, 1.2))
    assert out[0].tolist() == [0.0] * 4 and out[-1].tolist() == [1.0] * 4


def test_merge_blend_overlaps_remaining_old_actions_then_continues_in_new():
    buf = ActionBuffer()
    old = np.arange(50, dtype=np.float32)[:, None].repeat(4, 1)
    buf.replace(old)
    for _ in range(23):
        buf.pop()
    new = 1000 + np.arange(50, dtype=np.float32)[:, None].repeat(4, 1)
    n = merge_chunk(buf, new, "blend", beta=1.2)
    assert n == 27 and len(buf) == 50
    w = blend_weights(27, 1.2)[:, None]
    np.testing.assert_allclose(buf.actions[:27], w * old[23:] + (1 - w) * new[:27], rtol=1e-6)
    np.testing.assert_array_equal(buf.actions[27:], new[27:])


def test_merge_blend_with_one_or_no_old_action_takes_the_new_chunk():
    new = np.full((10, 4), 7.0, np.float32)
    for left in (0, 1):
        buf = ActionBuffer()
        buf.replace(np.zeros((left, 4), np.float32))
        assert merge_chunk(buf, new, "blend") == left
        np.testing.assert_array_equal(buf.actions, new)


def test_merge_drop_elapsed_keeps_the_rest_of_the_new_chunk():
    buf = ActionBuffer()
    buf.replace(np.zeros((30, 4), np.float32))
    new = np.arange(50, dtype=np.float32)[:, None].repeat(4, 1)
    assert merge_chunk(buf, new, "drop_elapsed", elapsed_steps=8) == 0
    assert buf.actions[0, 0] == 8 and len(buf) == 42
    buf.pop()
    assert buf.actions[0, 0] == 9 and buf.actions.shape == (41, 4)
    with pytest.raises(ValueError, match="more than the chunk"):
        merge_chunk(buf, new, "drop_elapsed", elapsed_steps=50)
    with pytest.raises(ValueError, match="merge rule"):
        merge_chunk(buf, new, "average")
