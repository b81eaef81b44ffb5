"""Hand-computed checks of misco_jax.metrics (best fitness, CFTA, KDE, MDS, ACR) and its input validation."""

import math

import numpy as np
import pytest

from misco_jax import metrics as M

_trapz = getattr(np, "trapezoid", None) or np.trapz


# ----------------------------------------------------------------------------------------- best fitness


def test_best_so_far_1d_and_2d():
    np.testing.assert_array_equal(M.best_so_far([1.0, 3.0, 2.0, 5.0, 4.0]), [1, 3, 3, 5, 5])
    np.testing.assert_array_equal(M.best_so_far([[-2, -3, -1], [0, 0, 7]]), [[-2, -2, -1], [0, 0, 7]])


def test_best_fitness_curve_every_generation():
    counts, best = M.best_fitness_curve([1, 3, 2, 5, 4, 0], per=2)
    np.testing.assert_array_equal(counts, [2, 4, 6])
    np.testing.assert_array_equal(best, [3, 5, 5])
    # a partial last generation is appended so the curve ends at the last evaluation
    counts, best = M.best_fitness_curve([1, 3, 2, 5, 6], per=2)
    np.testing.assert_array_equal(counts, [2, 4, 5])
    np.testing.assert_array_equal(best, [3, 5, 6])
    # fewer evaluations than one generation
    counts, best = M.best_fitness_curve([4, 1], per=25)
    np.testing.assert_array_equal(counts, [2])
    np.testing.assert_array_equal(best, [4])
    # 1000 evaluations -> 40 generations of 25 for MISCO
    counts, best = M.best_fitness_curve(np.arange(1000.0), per=25)
    assert counts.shape == (40,) and counts[0] == 25 and counts[-1] == 1000 and best[-1] == 999
    # runs along the first axis
    counts, best = M.best_fitness_curve([[1, 2, 0, 0], [5, 0, 0, 6]], per=2)
    np.testing.assert_array_equal(best, [[2, 2], [5, 6]])


def test_best_fitness_curve_rejects_bad_per():
    for per in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="per must be a positive integer"):
            M.best_fitness_curve([1.0, 2.0], per=per)


# ----------------------------------------------------------------------------------------- CFTA


def test_cfta_hand_values():
    np.testing.assert_allclose(M.cfta([1, 3, 2]), [1.0, 2.0, 2.0])
    np.testing.assert_allclose(M.cfta([4, 0, -1, 1]), [4.0, 2.0, 1.0, 1.0])
    np.testing.assert_allclose(M.cfta([[1, 3, 2], [0, 2, 7]]), [[1, 2, 2], [0, 1, 3]])


# ----------------------------------------------------------------------------------------- KDE


def test_kde_two_samples_hand_density():
    # samples {0, 2}: s = sqrt(2) (ddof 1), Scott factor 2^(-1/5), h = 2^(1/2 - 1/5) = 2^0.3 = 1.2311444133...
    # at x = 1 both kernels are 1 away: phi(1/h)/h = exp(-0.5/1.5157165665) / (1.2311444133 * 2.5066282746)
    #                                              = 0.7190181 / 3.0859970 = 0.2329900...
    # at x = 0: 0.5 * (phi(0) + phi(2/h)) / h = 0.5 * (0.3989423 + 0.1066250) / 1.2311444 = 0.2053237...
    g, d = M.fitness_kde([0.0, 2.0], grid=[1.0, 0.0, 2.0])
    np.testing.assert_array_equal(g, [1.0, 0.0, 2.0])
    np.testing.assert_allclose(d, [0.23299001857548163, 0.20532372038914984, 0.20532372038914984], rtol=1e-12)


def test_kde_integrates_to_one_on_default_grid():
    rng = np.random.default_rng(0)
    f = np.concatenate([rng.normal(2.0, 0.5, 300), rng.normal(8.0, 1.0, 100)])
    g, d = M.fitness_kde(f)
    assert g.shape == d.shape == (512,)
    assert (d >= 0).all()
    assert abs(_trapz(d, g) - 1.0) < 1e-3
    g, d = M.fitness_kde(f, bandwidth="silverman", n_grid=2000)
    assert abs(_trapz(d, g) - 1.0) < 1e-3


def test_kde_matches_scipy_when_available():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(1)
    f = rng.gamma(2.0, 1.5, 57)
    grid = np.linspace(-2, 15, 101)
    for bw in ("scott", "silverman", 0.3):
        _, d = M.fitness_kde(f, grid=grid, bandwidth=bw)
        np.testing.assert_allclose(d, stats.gaussian_kde(f, bw_method=bw)(grid), rtol=1e-10, atol=1e-14)


def test_kde_degenerate_inputs_use_unit_std():
    # one value: factor 1^(-1/5) = 1, s := 1 -> h = 1, density at the value = 1/sqrt(2 pi)
    g, d = M.fitness_kde([3.0], grid=[3.0, 4.0])
    np.testing.assert_allclose(d, [0.3989422804014327, 0.24197072451914337], rtol=1e-12)
    # four equal values: h = 4^(-1/5) * 1 = 0.7578582833, density at the value = 0.3989422804 / h
    g, d = M.fitness_kde([5.0, 5.0, 5.0, 5.0], grid=[5.0])
    np.testing.assert_allclose(d, [0.5264074949314687], rtol=1e-12)
    g, d = M.fitness_kde([5.0, 5.0, 5.0, 5.0])
    assert abs(_trapz(d, g) - 1.0) < 1e-3


def test_kde_validation():
    with pytest.raises(ValueError, match="empty"):
        M.fitness_kde([])
    with pytest.raises(ValueError, match="NaN"):
        M.fitness_kde([1.0, float("nan")])
    with pytest.raises(ValueError, match="1-D"):
        M.fitness_kde([[1.0, 2.0]])
    with pytest.raises(ValueError, match="bandwidth"):
        M.fitness_kde([1.0, 2.0], bandwidth="wide")
    with pytest.raises(ValueError, match="positive"):
        M.fitness_kde([1.0, 2.0], bandwidth=0.0)
    with pytest.raises(ValueError, match="grid contains NaN"):
        M.fitness_kde([1.0, 2.0], grid=[0.0, float("nan")])


# ----------------------------------------------------------------------------------------- MDS


def _three_bodies():
    # A: all empty; B: voxel (0,0) rigid; C: voxel (0,0) soft and voxel (0,1) vertical actuator.
    a = np.zeros((5, 5), dtype=np.int32)
    b = a.copy()
    b[0, 0] = 1
    c = a.copy()
    c[0, 0] = 2
    c[0, 1] = 4
    return np.stack([a, b, c])


def test_mds_three_bodies_by_hand():
    bodies = _three_bodies()
    # MV: position (0,0) holds {0,1,2}: mean 1, var (1+0+1)/3 = 2/3;
    #     position (0,1) holds {0,0,4}: mean 4/3, var (16/9 + 16/9 + 64/9)/3 = 32/9; other positions 0.
    #     MV = 2/3 + 32/9 = 38/9.
    assert M.morphological_variance(bodies) == pytest.approx(38 / 9, rel=1e-12)
    # MHD: H(A,B) = 1, H(A,C) = 2, H(B,C) = 2 -> 5/3.
    assert M.mean_hamming_distance(bodies) == pytest.approx(5 / 3, rel=1e-12)
    # MDS = 0.5 * 38/9 + 0.5 * 5/3 = 19/9 + 5/6 = 53/18.
    assert M.mds(bodies, [7.0, 8.0, 9.0], threshold=1.0) == pytest.approx(53 / 18, rel=1e-12)
    # (n, 25) flat bodies give the same value
    assert M.mds(bodies.reshape(3, 25), [7.0, 8.0, 9.0], threshold=1.0) == pytest.approx(53 / 18, rel=1e-12)


def test_mds_uses_only_strictly_above_threshold():
    bodies = _three_bodies()
    other = np.full((2, 5, 5), 3, dtype=np.int64)  # very different bodies that must be ignored
    all_bodies = np.concatenate([bodies, other])
    fitness = [7.0, 8.0, 9.0, 5.0, 0.5]  # body 4 sits exactly on the threshold: not a high performer
    assert M.mds(all_bodies, fitness, threshold=5.0) == pytest.approx(53 / 18, rel=1e-12)


def test_mds_two_identical_and_two_opposite_bodies():
    same = np.full((2, 25), 2)
    assert M.mds(same, [1.0, 1.0], 0.0) == 0.0
    # codes 0 and 4 everywhere: var per position = 4, MV = 100; MHD = 25; MDS = 62.5
    opp = np.stack([np.zeros(25, int), np.full(25, 4)])
    assert M.mds(opp, [1.0, 1.0], 0.0) == pytest.approx(62.5)


def test_mds_is_na_with_fewer_than_two_high_performers():
    bodies = _three_bodies()
    assert math.isnan(M.mds(bodies, [1.0, 2.0, 9.0], threshold=5.0))  # one above
    assert math.isnan(M.mds(bodies, [1.0, 2.0, 3.0], threshold=5.0))  # none above
    assert math.isnan(M.mds(bodies, [5.0, 5.0, 9.0], threshold=5.0))  # ties at the threshold do not count


def test_mean_hamming_needs_two_bodies():
    with pytest.raises(ValueError, match="at least 2"):
        M.mean_hamming_distance(np.zeros((1, 5, 5), int))
    assert M.morphological_variance(np.zeros((1, 5, 5), int)) == 0.0


def test_mds_validation():
    bodies = _three_bodies()
    with pytest.raises(ValueError, match="disagree on the number of robots"):
        M.mds(bodies, [1.0, 2.0], 0.0)
    with pytest.raises(ValueError, match="material codes 0..4"):
        M.mds(bodies + 3, [1.0, 2.0, 3.0], 0.0)
    with pytest.raises(ValueError, match="material codes 0..4"):
        M.mds(bodies - 1, [1.0, 2.0, 3.0], 0.0)
    with pytest.raises(ValueError, match="non-integer"):
        M.mds(bodies + 0.5, [1.0, 2.0, 3.0], 0.0)
    with pytest.raises(ValueError, match="shape"):
        M.mds(np.zeros(25, int), [1.0], 0.0)
    with pytest.raises(ValueError, match="empty"):
        M.mds(np.zeros((0, 5, 5), int), [], 0.0)
    with pytest.raises(ValueError, match="fitness contains NaN"):
        M.mds(bodies, [1.0, float("nan"), 3.0], 0.0)
    with pytest.raises(ValueError, match="threshold must be finite"):
        M.mds(bodies, [1.0, 2.0, 3.0], float("nan"))


def test_high_performer_threshold_linear_quantile():
    # pooled {1,2,3,4,5}: q = 0.5 -> 3; q = 0.95 -> position 0.95 * 4 = 3.8 -> 4 + 0.8 * (5 - 4) = 4.8
    pools = [np.array([1.0, 2.0, 3.0]), np.array([[4.0], [5.0]])]
    assert M.high_performer_threshold(pools, q=0.5) == pytest.approx(3.0)
    assert M.high_performer_threshold(pools) == pytest.approx(4.8)
    assert M.high_performer_threshold(np.array([5.0, 1.0, 3.0, 2.0, 4.0])) == pytest.approx(4.8)
    assert M.high_performer_threshold([5.0, 1.0, 3.0, 2.0, 4.0]) == pytest.approx(4.8)
    # 20 values 0..19: 0.95 * 19 = 18.05 -> 18.05; only 19 exceeds it
    assert M.high_performer_threshold([np.arange(10.0), np.arange(10.0, 20.0)]) == pytest.approx(18.05)


def test_high_performer_threshold_validation():
    with pytest.raises(ValueError, match="empty"):
        M.high_performer_threshold([])
    with pytest.raises(ValueError, match="no fitness values"):
        M.high_performer_threshold([np.zeros(0), np.zeros(0)])
    with pytest.raises(ValueError, match="NaN"):
        M.high_performer_threshold([np.array([1.0]), np.array([np.nan])])
    with pytest.raises(ValueError, match=r"q must lie in \[0, 1\]"):
        M.high_performer_threshold([1.0, 2.0], q=95)


# ----------------------------------------------------------------------------------------- ACR


def test_acr_simple_sequences():
    # f* = 10, best [2, 6, 8] -> e = [8, 4, 2]: ACR_1 = 1 - 4/8 = 0.5, ACR_2 = 1 - (2/8)^(1/2) = 0.5
    np.testing.assert_allclose(M.acr_curve([2.0, 6.0, 8.0], 10.0), [0.5, 0.5], rtol=1e-12)
    assert M.acr([2.0, 6.0, 8.0], 10.0) == pytest.approx(0.5)
    # best [2, 6, 6, 9] -> e = [8, 4, 4, 1]: ACR = [1 - 1/2, 1 - (1/2)^(1/2), 1 - (1/8)^(1/3)]
    np.testing.assert_allclose(M.acr_curve([2.0, 6.0, 6.0, 9.0], 10.0), [0.5, 0.2928932188134524, 0.5], rtol=1e-12)
    # a per-generation maximum that drops (5 < 6) is turned into the best so far first
    np.testing.assert_allclose(M.acr_curve([2.0, 6.0, 5.0, 9.0], 10.0), [0.5, 0.2928932188134524, 0.5], rtol=1e-12)
    # no progress at all -> ACR 0
    assert M.acr([3.0, 3.0, 3.0], 10.0) == 0.0


def test_acr_edge_cases():
    # optimum (best known) reached at generation 2: e_2 = 0 -> ACR_2 = 1, and it stays 1
    np.testing.assert_allclose(M.acr_curve([2.0, 6.0, 10.0, 10.0], 10.0), [0.5, 1.0, 1.0])
    # optimum already in generation 0: e_0 = 0 -> undefined, NaN
    out = M.acr_curve([10.0, 10.0, 10.0], 10.0)
    assert out.shape == (2,) and np.isnan(out).all()
    assert math.isnan(M.acr([10.0, 10.0], 10.0))


def test_acr_averages_errors_over_runs():
    # runs [2, 6] and [4, 8], f* = 10: e = mean([8, 4], [6, 2]) = [7, 3] -> ACR_1 = 1 - 3/7 = 4/7
    assert M.acr([[2.0, 6.0], [4.0, 8.0]], 10.0) == pytest.approx(4 / 7, rel=1e-12)


def test_acr_validation():
    with pytest.raises(ValueError, match="K >= 1"):
        M.acr([1.0], 10.0)
    with pytest.raises(ValueError, match="empty"):
        M.acr([], 10.0)
    with pytest.raises(ValueError, match="below the best fitness"):
        M.acr([1.0, 11.0], 10.0)
    with pytest.raises(ValueError, match="f_star must be finite"):
        M.acr([1.0, 2.0], float("inf"))
    with pytest.raises(ValueError, match="NaN"):
        M.acr([1.0, float("nan")], 10.0)
    with pytest.raises(ValueError, match="1-D or 2-D"):
        M.acr(np.zeros((2, 2, 2)), 10.0)


def test_estimate_f_star_is_pooled_maximum():
    assert M.estimate_f_star([np.array([1.0, 7.5]), np.array([[3.0], [2.0]])]) == 7.5


# ----------------------------------------------------------------------------------------- shared validation


@pytest.mark.parametrize("fn", [M.best_so_far, M.cfta])
def test_fitness_validation(fn):
    with pytest.raises(ValueError, match="empty"):
        fn([])
    with pytest.raises(ValueError, match="NaN"):
        fn([1.0, float("nan")])
    with pytest.raises(ValueError, match="inf"):
        fn([1.0, float("inf")])
    with pytest.raises(ValueError, match="1-D or 2-D"):
        fn(np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="1-D or 2-D"):
        fn(3.0)
    with pytest.raises(ValueError, match="numeric"):
        fn(["a", "b"])


def test_a12_mann_whitney_and_holm_on_hand_computed_cases():
    from misco_jax.metrics import a12, a12_interval, holm, mann_whitney_u, mean_interval

    assert a12([4, 5, 6], [1, 2, 3]) == 1.0 and a12([1, 2, 3], [4, 5, 6]) == 0.0
    assert a12([1, 2, 3], [1, 2, 3]) == 0.5
    assert a12([2, 2], [1, 2]) == 0.75  # pairs: > 2 of 4, = 2 of 4 -> 0.5 + 0.25
    # complete separation of 5 and 5: exactly 2 of the C(10, 5) = 252 splits are as extreme
    u, p = mann_whitney_u([1, 2, 3, 4, 5], [6, 7, 8, 9, 10])
    assert u == 0.0 and p == pytest.approx(2 / 252)
    assert mann_whitney_u([1.0, 2, 3], [1, 2, 3]) == (4.5, 1.0)
    # with 3 seeds no two-sided test gets below 0.1 (2 of C(6, 3) = 20 splits)
    assert mann_whitney_u([1, 2, 3], [4, 5, 6])[1] == pytest.approx(0.1)
    # the normal approximation agrees with the exact test where both apply
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1, 9), rng.normal(1, 1, 9)
    exact = mann_whitney_u(x, y)[1]
    approx = mann_whitney_u(x, y, exact_limit=0)[1]
    assert abs(exact - approx) < 0.02, (exact, approx)
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    np.testing.assert_allclose(holm([0.5, 0.001]), [0.5, 0.002])
    lo, hi = a12_interval([4, 5, 6, 7], [1, 2, 3, 5])
    assert 0.5 < lo <= a12([4, 5, 6, 7], [1, 2, 3, 5]) <= hi <= 1.0
    m, lo, hi = mean_interval(np.array([[1.0, 2.0], [3.0, 2.0]]))
    np.testing.assert_allclose(m, [2.0, 2.0])
    np.testing.assert_allclose(hi - m, [12.706 * np.sqrt(2) / np.sqrt(2), 0.0])
