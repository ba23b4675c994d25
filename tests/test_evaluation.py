"""Tests of the env-agnostic evaluation statistics: normalised score, bootstrap CI, IQM."""

import math

import numpy as np
import pytest
import torch

from c3f.evaluation import bootstrap_ci, iqm, normalised_score


# -- normalised_score -------------------------------------------------------------------------------
def test_normalised_score_is_zero_at_stop_and_one_at_reference():
    assert normalised_score(3000.0, 3000.0, 5000.0) == 0.0
    assert normalised_score(5000.0, 3000.0, 5000.0) == 1.0
    assert normalised_score(3500.0, 3000.0, 5000.0) == 0.25
    assert normalised_score(2000.0, 3000.0, 5000.0) == -0.5  # worse than stopping
    # A reference below the floor flips the scale, as the formula says.
    assert normalised_score(2.0, 3.0, 1.0) == 0.5
    assert isinstance(normalised_score(4000, 3000, 5000), float)


def test_normalised_score_keeps_the_input_type_and_broadcasts():
    returns = np.array([[3000.0, 10.0], [5000.0, 30.0]])  # [runs, tasks]
    stop, reference = np.array([3000.0, 10.0]), np.array([5000.0, 20.0])  # per task
    np.testing.assert_allclose(normalised_score(returns, stop, reference), [[0.0, 0.0], [1.0, 2.0]])

    score = normalised_score(torch.tensor([4000.0, 4500.0], dtype=torch.float64), 3000.0, 5000.0)
    assert isinstance(score, torch.Tensor) and score.dtype == torch.float64
    torch.testing.assert_close(score, torch.tensor([0.5, 0.75], dtype=torch.float64))
    score = normalised_score(4000.0, torch.tensor(3000.0), torch.tensor(5000.0))
    assert isinstance(score, torch.Tensor) and score.item() == pytest.approx(0.5)
    score = normalised_score(torch.tensor([4000]), 3000, 5000)  # integer tensor -> float32
    assert score.dtype == torch.float32 and score.tolist() == [0.5]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((1.0, 2.0, 2.0), "reference_return=2.0 equals stop_return=2.0"),
        ((1.0, np.array([1.0, 2.0]), np.array([3.0, 2.0])), "reference_return=.* equals stop_return="),
        ((math.nan, 0.0, 1.0), "returns=nan has non-finite entries"),
        ((0.5, math.inf, 1.0), "stop_return=inf has non-finite entries"),
        ((0.5, 0.0, torch.tensor([1.0, math.nan])), "reference_return=.* has non-finite entries"),
        (("high", 0.0, 1.0), "returns='high' is not numeric"),
    ],
)
def test_normalised_score_rejects_bad_inputs_naming_them(args, message):
    with pytest.raises(ValueError, match=message):
        normalised_score(*args)


# -- bootstrap_ci -----------------------------------------------------------------------------------
def test_bootstrap_ci_of_two_values_spans_the_resample_means():
    # Resample means of [0, 1] are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4: the 2.5 % and
    # 97.5 % percentiles are 0 and 1; a 40 % interval (30 % and 70 %) is the point 0.5.
    assert bootstrap_ci([0.0, 1.0], n_resamples=4000, seed=0) == (0.5, 0.0, 1.0)
    assert bootstrap_ci([0.0, 1.0], confidence=0.4, n_resamples=4000, seed=0) == (0.5, 0.5, 0.5)


def test_bootstrap_ci_matches_the_normal_approximation_on_many_runs():
    values = np.random.default_rng(1).normal(10.0, 2.0, size=400)
    mean, low, high = bootstrap_ci(values, n_resamples=4000, seed=3)
    se = values.std(ddof=1) / math.sqrt(len(values))  # the CLT oracle: mean +- 1.96 se
    assert mean == pytest.approx(values.mean())
    assert low == pytest.approx(mean - 1.96 * se, abs=0.2 * se)
    assert high == pytest.approx(mean + 1.96 * se, abs=0.2 * se)


def test_bootstrap_ci_is_deterministic_per_seed_and_contains_the_mean():
    values = torch.tensor([1.0, 4.0, 2.0, 8.0, 5.0])
    a = bootstrap_ci(values, n_resamples=500, seed=7)
    assert a == bootstrap_ci(values.numpy(), n_resamples=500, seed=7)
    assert a != bootstrap_ci(values, n_resamples=500, seed=8)
    mean, low, high = a
    assert mean == pytest.approx(4.0) and low < mean < high
    assert all(isinstance(x, float) for x in a)


def test_bootstrap_ci_over_runs_of_curves_is_per_column():
    values = np.array([[0.0, 5.0, 1.0], [1.0, 5.0, 3.0]])  # [runs, points of a curve]
    mean, low, high = bootstrap_ci(values, n_resamples=4000, seed=0)
    np.testing.assert_allclose(mean, [0.5, 5.0, 2.0])
    np.testing.assert_allclose(low, [0.0, 5.0, 1.0])
    np.testing.assert_allclose(high, [1.0, 5.0, 3.0])
    one_run = bootstrap_ci(values[:1], n_resamples=10)  # one run: the interval is the point
    for part in one_run:
        np.testing.assert_array_equal(part, values[0])


@pytest.mark.parametrize(
    ("values", "kwargs", "message"),
    [
        ([], {}, r"values has shape \(0,\)"),
        (3.0, {}, r"values has shape \(\)"),
        ([1.0, math.nan], {}, "values=.* has non-finite entries"),
        ([1.0, 2.0], {"confidence": 1.0}, "confidence=1.0 is invalid; expected a number in \\(0, 1\\)"),
        ([1.0, 2.0], {"n_resamples": 0}, "n_resamples=0 is invalid"),
        ([1.0, 2.0], {"seed": "0"}, "seed='0' is not an int"),
    ],
)
def test_bootstrap_ci_rejects_bad_inputs_naming_them(values, kwargs, message):
    with pytest.raises(ValueError, match=message):
        bootstrap_ci(values, **kwargs)


# -- iqm ------------------------------------------------------------------------------------------
def test_iqm_of_hand_computed_cases():
    # 8 values: drop the 2 smallest (-50, 1) and the 2 largest (6, 100), mean of 2, 3, 4, 5.
    assert iqm([5.0, 1.0, 3.0, 2.0, 4.0, 100.0, 6.0, -50.0]) == pytest.approx((2 + 3 + 4 + 5) / 4)
    # 5 values: floor(5 / 4) = 1 cut at each end.
    assert iqm(np.array([10.0, 0.0, 1.0, 2.0, 3.0])) == pytest.approx(2.0)
    assert iqm(torch.tensor([[1.0, 2.0], [3.0, 4.0]])) == pytest.approx(2.5)  # flattened
    assert iqm([7.0]) == 7.0


def test_iqm_is_robust_to_one_outlier_and_rejects_bad_inputs():
    values = np.arange(8.0)
    assert iqm(np.append(values[:-1], 1e9)) == iqm(values)
    with pytest.raises(ValueError, match="values is empty"):
        iqm([])
    with pytest.raises(ValueError, match="values=.* has non-finite entries"):
        iqm([1.0, math.inf])
