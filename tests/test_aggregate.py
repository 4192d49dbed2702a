"""care_jax.metrics.aggregate's statistics over several seeds (the prediction interval of one more
seed, the correlation and line fit of per-run quantities) against closed forms, NumPy and
simulation."""

import numpy as np
import pytest

from care_jax.metrics import aggregate


def test_line_prediction_matches_the_closed_form_least_squares_line():
    x, y = np.array([0.0, 1.0, 2.0, 3.0]), np.array([1.0, 2.0, 2.0, 5.0])
    slope = ((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum()  # 1.2
    intercept = y.mean() - slope * x.mean()  # 0.7
    sd = np.sqrt(((y - slope * x - intercept) ** 2).sum() / (len(x) - 2))
    res = aggregate.line_prediction(x, y, 4.0)
    assert res["predicted"] == pytest.approx(intercept + 4.0 * slope) and res["predicted"] == pytest.approx(5.5)
    assert res["half"] == pytest.approx(2 * sd) and res["n"] == 4
    assert aggregate.line_prediction([0.0, 1.0], [0.0, 1.0], 2.0) is None  # no residual left
    assert aggregate.line_prediction([1.0, 1.0, 1.0], [0.0, 1.0, 2.0], 2.0) is None  # constant x
    with pytest.raises(ValueError, match="3 x values but 2 y values"):
        aggregate.line_prediction([0.0, 1.0, 2.0], [0.0, 1.0], 2.0)


@pytest.mark.parametrize("seed", range(5))
def test_correlation_matches_a_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=11)
    y = 0.5 * x + rng.normal(size=11)
    c = aggregate.correlation(x, y)
    rank = lambda v: np.argsort(np.argsort(v)).astype(float)  # noqa: E731 (no ties in continuous data)
    assert c["n"] == 11
    assert c["pearson"] == pytest.approx(np.corrcoef(x, y)[0, 1])
    assert c["spearman"] == pytest.approx(np.corrcoef(rank(x), rank(y))[0, 1])
    assert c["slope"] == pytest.approx(np.polyfit(x, y, 1)[0])
    assert 0.0 < c["p"] <= 1.0
    # 20,000 random relabellings: never 0, at least 1 / 20,001 even for a perfect fit
    assert aggregate.correlation(x, 2 * x + 1)["p"] == pytest.approx(1 / 20001)


def test_correlation_permutation_p_is_exact_for_few_runs():
    # 4 runs in the same order: of the 24 relabellings only it and its reverse reach |r| = 1
    c = aggregate.correlation([1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 9.0])
    assert c["spearman"] == pytest.approx(1.0) and c["p"] == pytest.approx(2 / 24)
    # ties share their average rank: ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4)
    tied = aggregate.correlation([1.0, 2.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0])
    assert tied["spearman"] == pytest.approx(np.corrcoef([1, 2.5, 2.5, 4], [1, 2, 3, 4])[0, 1])
    assert aggregate.correlation([1.0, 2.0], [1.0, 2.0]) is None  # too few runs
    assert aggregate.correlation([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) is None  # constant x
    with pytest.raises(ValueError, match="3 x values but 2 y values"):
        aggregate.correlation([1.0, 2.0, 3.0], [1.0, 2.0])


@pytest.mark.parametrize("df", [1, 2, 4, 9, 30])
def test_t975_covers_95_percent_of_students_t(df):
    """Against numpy's own Student t sampler, not the table the quantile comes from."""
    x = np.random.default_rng(df).standard_t(df, 400_000)
    assert np.mean(np.abs(x) <= aggregate.t975(df)) == pytest.approx(0.95, abs=0.002)


def test_t975_rejects_zero_degrees_of_freedom():
    with pytest.raises(ValueError, match="df must be >= 1"):
        aggregate.t975(0)


@pytest.mark.parametrize("k", [2, 4, 5])
def test_prediction_interval_covers_one_more_draw_95_percent_of_the_time(k):
    rng = np.random.default_rng(k)
    draws = rng.normal(3.0, 2.0, (20_000, k + 1))
    hits = 0
    for row in draws:
        lo, hi = aggregate.prediction_interval(row[:k])
        hits += lo <= row[k] <= hi
    assert hits / len(draws) == pytest.approx(0.95, abs=0.01)
    assert aggregate.prediction_interval([1.0]) is None


def test_spearman_matches_the_rank_definition():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=20), rng.normal(size=20)
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    assert aggregate.spearman(a, b) == pytest.approx(np.corrcoef(ra, rb)[0, 1])
    assert aggregate.spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert aggregate.spearman([1, 1, 2], [1, 1, 2]) == pytest.approx(1.0)  # ties share their mean rank
    assert np.isnan(aggregate.spearman([1, 1, 1], [1, 2, 3]))
