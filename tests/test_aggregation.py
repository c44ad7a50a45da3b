"""Aggregation strategies (Eq. 7-9) against hand-worked numbers and invariants."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from wqe.aggregation import STRATEGIES, choose, critic_weights, scores


def sm(row):
    e = [math.exp(x - max(row)) for x in row]
    return [x / sum(e) for x in e]


Q = [[1.0, 2.0], [3.0, 0.0]]


def test_average_hand_worked():
    # mean over critics: [(1+3)/2, (2+0)/2]
    assert scores(Q, None, "average").tolist() == pytest.approx([2.0, 1.0])


def test_softmax_average_hand_worked():
    # per-critic softmax over actions, then the plain mean over critics
    r0, r1 = sm([1, 2]), sm([3, 0])
    expected = [(r0[0] + r1[0]) / 2, (r0[1] + r1[1]) / 2]
    assert expected == pytest.approx([0.61075, 0.38925], abs=1e-5)
    assert scores(Q, None, "softmax_average").tolist() == pytest.approx(expected)


def test_tderror_uses_softmax_of_raw_weights():
    # W_raw = [ln 9, 0] -> W = [0.9, 0.1]; q_w = W^T Q = [0.9*1 + 0.1*3, 0.9*2 + 0.1*0] = [1.2, 1.8]
    w_raw = [math.log(9.0), 0.0]
    assert critic_weights(w_raw).tolist() == pytest.approx([0.9, 0.1])
    assert scores(Q, w_raw, "tderror").tolist() == pytest.approx([1.2, 1.8])
    assert int(choose(Q, w_raw, "tderror")) == 1
    # The other weighting flips the choice: W = [0.25, 0.75] -> [2.5, 0.5]
    assert scores(Q, [0.0, math.log(3.0)], "tderror").tolist() == pytest.approx([2.5, 0.5])
    assert int(choose(Q, [0.0, math.log(3.0)], "tderror")) == 0


def test_softmax_tderror_hand_worked():
    r0, r1 = sm([1, 2]), sm([3, 0])
    expected = [0.9 * r0[0] + 0.1 * r1[0], 0.9 * r0[1] + 0.1 * r1[1]]
    assert expected == pytest.approx([0.33730, 0.66270], abs=1e-5)
    assert scores(Q, [math.log(9.0), 0.0], "softmax_tderror").tolist() == pytest.approx(expected)


def test_average_strategies_ignore_weights():
    w_raw = [5.0, -5.0]
    assert scores(Q, w_raw, "average").tolist() == scores(Q, None, "average").tolist()
    assert scores(Q, w_raw, "softmax_average").tolist() == scores(Q, None, "softmax_average").tolist()


def test_average_and_softmax_average_pick_different_actions():
    # average: [(0+1+1)/3, (3+0+0)/3] = [0.667, 1.0] -> action 1
    # softmax_average: critic 0 gives [0.047, 0.953], critics 1-2 give [0.731, 0.269] each:
    # sum [1.510, 1.490] -> action 0 (two mild votes beat one confident vote)
    q = [[0.0, 3.0], [1.0, 0.0], [1.0, 0.0]]
    assert int(choose(q, None, "average")) == 1
    assert int(choose(q, None, "softmax_average")) == 0
    assert scores(q, None, "softmax_average").tolist() == pytest.approx([1.5096 / 3, 1.4904 / 3], abs=1e-4)


def test_huge_critic_dominates_average_but_not_softmax():
    # Critic 0 is on a 1e6 scale and prefers action 1; three ordinary critics prefer action 0.
    q = [[0.0, 1e6], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]
    assert int(choose(q, None, "average")) == 1
    assert int(choose(q, None, "softmax_average")) == 0
    assert int(choose(q, None, "softmax_tderror")) == 0
    # Its softmax is one-hot, so it contributes exactly one vote: [0 + 3*0.731, 1 + 3*0.269] / 4
    assert scores(q, None, "softmax_average").tolist() == pytest.approx([3 * 0.7310586 / 4, (1 + 3 * 0.2689414) / 4])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_extreme_finite_values_stay_finite(strategy):
    big = np.finfo(np.float32).max
    q = np.array([[big, -big, 0.0], [big, big, -big]], dtype=np.float32)
    out = scores(q, [1e300, -1e300], strategy)
    assert torch.isfinite(out).all(), out


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_nonfinite_critic_is_dropped(strategy):
    good = [[1.0, 2.0, 0.5]]
    for bad in ([math.nan] * 3, [math.inf, 0.0, 0.0], [0.0, -math.inf, 1.0]):
        out = scores([bad] + good, [0.0, 0.0], strategy)
        assert not torch.isnan(out).any()
        assert out.tolist() == pytest.approx(scores(good, [0.0], strategy).tolist())


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_nan_action_is_never_chosen(strategy):
    q = [[1.0, math.nan, 0.0], [2.0, math.nan, 3.0]]
    out = scores(q, None, strategy)
    assert out[1].item() == -math.inf and torch.isfinite(out[[0, 2]]).all()
    assert int(choose(q, None, strategy)) in (0, 2)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_all_nonfinite_gives_no_nan(strategy):
    out = scores([[math.nan, math.inf], [math.inf, math.nan]], [math.nan, 0.0], strategy)
    assert not torch.isnan(out).any()


def test_nonfinite_raw_weight_counts_as_zero():
    assert critic_weights([math.nan, 0.0, 0.0]).tolist() == pytest.approx([0.0, 0.5, 0.5])
    assert scores(Q, [math.nan, 0.0], "tderror").tolist() == pytest.approx([3.0, 0.0])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_leading_dims_match_a_loop(strategy):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 5, 3, 4)) * 10
    w = rng.normal(size=(2, 5, 3))
    out = scores(q, w, strategy)
    assert out.shape == (2, 5, 4)
    for i in range(2):
        for j in range(5):
            assert out[i, j].tolist() == pytest.approx(scores(q[i, j], w[i, j], strategy).tolist())


def test_unknown_strategy():
    with pytest.raises(ValueError, match="unknown aggregation 'median'"):
        scores(Q, None, "median")


finite = st.floats(-1e6, 1e6, allow_nan=False, width=64)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (3, 4), elements=finite), arrays(np.float64, (3,), elements=st.floats(-20, 20)),
       arrays(np.float64, (3, 1), elements=finite))
def test_softmax_strategies_invariant_to_per_critic_shift(q, w, shift):
    # Eq. 7 is a softmax per critic, so adding a constant to one critic's row changes nothing.
    for strategy in ("softmax_average", "softmax_tderror"):
        a = scores(q, w, strategy)
        b = scores(q + shift, w, strategy)
        assert torch.allclose(a, b, atol=1e-6)
        assert a.sum().item() == pytest.approx(1.0)  # a mixture of distributions is a distribution


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (4, 3), elements=finite), st.floats(0.01, 100))
def test_raw_strategies_scale_equivariant(q, c):
    # Raw-Q scores scale with the critics, so the chosen action does not change under a positive scale.
    for strategy in ("average", "tderror"):
        assert torch.allclose(scores(q * c, None, strategy), scores(q, None, strategy) * c, rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("strategy", ["average", "softmax_average", "tderror", "softmax_tderror"])
def test_fast_finite_path_equals_the_nan_safe_path(strategy):
    # The per-step fast path (finite input, a few numpy ops) against the general masked implementation.
    from wqe.aggregation import _scores_finite, _scores_safe

    rng = np.random.default_rng(7)
    for shape in ((1, 1), (3, 3), (8, 8), (5, 4, 8, 8)):
        q = rng.normal(size=shape) * rng.choice([0.01, 1.0, 1e3, 1e6])  # including logits that overflow exp
        w_raw = rng.normal(size=shape[:-1]) * 3
        fast = _scores_finite(q, w_raw, strategy)
        assert fast is not None
        np.testing.assert_allclose(fast, _scores_safe(q, w_raw, strategy).numpy(), rtol=1e-12, atol=1e-12)
    q = rng.normal(size=(4, 4))
    q[1, 2] = np.nan
    assert _scores_finite(q, None, strategy) is None  # non-finite input takes the documented safe path
