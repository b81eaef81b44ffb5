"""Evaluation metrics of the MISCO paper (best fitness, CFTA, fitness KDE, MDS, ACR) as pure NumPy functions."""

from __future__ import annotations

import math
from typing import Iterable, Sequence, Union

import numpy as np

ArrayLike = Union[np.ndarray, Sequence[float]]

N_MATERIALS = 5  # voxel codes 0 (empty), 1 (rigid), 2 (soft), 3 (horizontal actuator), 4 (vertical actuator)

__all__ = [
    "best_so_far",
    "best_fitness_curve",
    "cfta",
    "fitness_kde",
    "morphological_variance",
    "mean_hamming_distance",
    "mds",
    "high_performer_threshold",
    "estimate_f_star",
    "acr_curve",
    "acr",
]


# ----------------------------------------------------------------------------------------- validation


def _finite_array(x, name: str, ndims: Iterable[int] = (1,)) -> np.ndarray:
    """`x` as a float64 array with ndim in `ndims`, non-empty along every axis and free of NaN/inf."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be numeric, got {type(x).__name__}: {e}") from None
    ndims = tuple(ndims)
    if a.ndim not in ndims:
        want = " or ".join(f"{d}-D" for d in ndims)
        raise ValueError(f"{name} must be {want}, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name} is empty (shape {a.shape})")
    if np.isnan(a).any():
        raise ValueError(f"{name} contains NaN")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains inf")
    return a


def _finite_scalar(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _bodies(bodies) -> np.ndarray:
    """Validate a batch of bodies (n, 5, 5) or (n, 25) of integer material codes 0..4; returns (n, P) int64."""
    try:
        b = np.asarray(bodies)
    except (TypeError, ValueError) as e:
        raise ValueError(f"bodies must be an integer array: {e}") from None
    if b.ndim < 2:
        raise ValueError(f"bodies must have shape (n, 5, 5) or (n, 25), got shape {b.shape}")
    if b.shape[0] == 0:
        raise ValueError(f"bodies is empty (shape {b.shape})")
    b = b.reshape(b.shape[0], -1)
    if b.shape[1] == 0:
        raise ValueError("bodies have no voxel positions")
    if not (np.issubdtype(b.dtype, np.integer) or np.issubdtype(b.dtype, np.floating)):
        raise ValueError(f"bodies must hold integer material codes, got dtype {b.dtype}")
    if np.issubdtype(b.dtype, np.floating):
        if np.isnan(b).any():
            raise ValueError("bodies contain NaN")
        if not np.isfinite(b).all() or (b != np.round(b)).any():
            raise ValueError(f"bodies must hold integer material codes 0..{N_MATERIALS - 1}, got non-integer values")
    b = b.astype(np.int64)
    if b.min() < 0 or b.max() >= N_MATERIALS:
        raise ValueError(f"bodies must hold material codes 0..{N_MATERIALS - 1}, got values in [{b.min()}, {b.max()}]")
    return b


# ----------------------------------------------------------------------------------------- best fitness


def best_so_far(fitness: ArrayLike) -> np.ndarray:
    """Running maximum of fitness in evaluation order: out[..., N-1] = max_{i <= N} f_i.

    `fitness` is (n_evals,) or (n_runs, n_evals); the maximum runs along the last axis. Averaging over
    runs (the paper averages 3) is left to the caller. Paper Sec. "Best fitness" / Fig. best_fitness(b);
    the table value is the entry at N = 1000.
    """
    f = _finite_array(fitness, "fitness", ndims=(1, 2))
    return np.maximum.accumulate(f, axis=-1)


def best_fitness_curve(fitness: ArrayLike, per: int = 25):
    """Best-so-far fitness sampled every `per` evaluations, i.e. at generation granularity.

    For MISCO the order of evaluations inside a generation of `per` (= population size 25) robots is
    arbitrary, so only the values after whole generations are meaningful. Returns `(n_evals, best)`:
    `n_evals` = [per, 2*per, ...] (int array) and `best[..., j]` = best_so_far(fitness)[..., n_evals[j]-1].
    If the number of evaluations is not a multiple of `per`, the final (partial-generation) count is
    appended so the curve always ends at the last evaluation.
    """
    if isinstance(per, bool) or not isinstance(per, (int, np.integer)) or per < 1:
        raise ValueError(f"per must be a positive integer, got {per!r}")
    b = best_so_far(fitness)
    n = b.shape[-1]
    counts = np.arange(per, n + 1, per, dtype=np.int64)
    if counts.size == 0 or counts[-1] != n:
        counts = np.append(counts, n)
    return counts, b[..., counts - 1]


# ----------------------------------------------------------------------------------------- CFTA


def cfta(fitness: ArrayLike) -> np.ndarray:
    """Cumulative fitness time average: CFTA(N) = (1/N) * sum_{i <= N} f_i in evaluation order.

    `fitness` is (n_evals,) or (n_runs, n_evals) (along the last axis). Paper Sec. "Cumulative fitness
    time average (CFTA)", Fig. best_fitness(c); CFTA at N = 1000 is the "total average fitness" table
    (Fig. boxplot(b)).
    """
    f = _finite_array(fitness, "fitness", ndims=(1, 2))
    n = np.arange(1, f.shape[-1] + 1, dtype=np.float64)
    return np.cumsum(f, axis=-1) / n


# ----------------------------------------------------------------------------------------- KDE


def fitness_kde(fitness: ArrayLike, grid: ArrayLike | None = None, bandwidth="scott", n_grid: int = 512):
    """Gaussian kernel density estimate of a 1-D fitness sample; returns `(grid, density)`.

    density(x) = (1/n) * sum_i phi((x - f_i) / h) / h,  phi = standard normal pdf,  h = factor * s,
    where s is the sample standard deviation with ddof = 1 and factor is, as in
    scipy.stats.gaussian_kde (1-D): "scott" -> n^(-1/5); "silverman" -> (3n/4)^(-1/5); a positive number
    -> that factor itself (scipy's scalar `bw_method` convention, *not* an absolute bandwidth).
    Paper Fig. boxplot(c): one KDE per method and task over all evaluated fitnesses (1000 x 3 runs).

    Degenerate input: when s is 0 or undefined (a single value, or all values equal) scipy fails on a
    singular covariance; here s is replaced by 1.0 (one fitness unit), so h = factor * 1.0 and the
    density is a Gaussian bump of that width centred on the repeated value. It still integrates to 1.

    `grid`: evaluation points (1-D, finite). By default `n_grid` equally spaced points from
    min(f) - 4h to max(f) + 4h, which holds all but < 1e-4 of the mass.
    """
    f = _finite_array(fitness, "fitness", ndims=(1,))
    n = f.size
    if isinstance(bandwidth, str):
        key = bandwidth.lower()
        if key == "scott":
            factor = n ** (-1.0 / 5.0)
        elif key == "silverman":
            factor = (n * 3.0 / 4.0) ** (-1.0 / 5.0)
        else:
            raise ValueError(f"bandwidth must be 'scott', 'silverman' or a positive number, got {bandwidth!r}")
    else:
        factor = _finite_scalar(bandwidth, "bandwidth")
        if factor <= 0:
            raise ValueError(f"bandwidth factor must be positive, got {factor}")
    s = float(np.std(f, ddof=1)) if n > 1 else 0.0
    if not s > 0.0:
        s = 1.0
    h = factor * s
    if grid is None:
        if isinstance(n_grid, bool) or not isinstance(n_grid, (int, np.integer)) or n_grid < 2:
            raise ValueError(f"n_grid must be an integer >= 2, got {n_grid!r}")
        g = np.linspace(f.min() - 4.0 * h, f.max() + 4.0 * h, int(n_grid))
    else:
        g = _finite_array(grid, "grid", ndims=(1,))
    density = np.zeros_like(g)
    norm = 1.0 / (n * h * math.sqrt(2.0 * math.pi))
    chunk = max(1, 2_000_000 // max(g.size, 1))  # bound the (grid x chunk) temporary
    for start in range(0, n, chunk):
        z = (g[:, None] - f[None, start : start + chunk]) / h
        density += np.exp(-0.5 * z * z).sum(axis=1)
    return g, density * norm


# ----------------------------------------------------------------------------------------- MDS


def morphological_variance(bodies: ArrayLike) -> float:
    """MV = sum over voxel positions of Var(material code at that position), population variance (ddof 0).

    `bodies`: (n, 5, 5) or (n, 25) integer codes 0..4, treated as numbers. The paper's prose says
    "entropy" but its equation (MDS, Sec. "Analysis of morphological diversity") says Var, and the
    published table (BO 44.00 on Jumper, above the entropy maximum of 41.5) confirms the variance; ddof
    is unstated, 0 is used. n >= 1 (one body gives 0).
    """
    b = _bodies(bodies)
    return float(np.var(b.astype(np.float64), axis=0, ddof=0).sum())


def mean_hamming_distance(bodies: ArrayLike) -> float:
    """MHD = 2/(n(n-1)) * sum_{i<j} Hamming(M_i, M_j), Hamming = number of voxel positions that differ.

    Ranges over [0, 25] for 5x5 bodies. Computed exactly without forming the pairs: at each position the
    number of differing pairs is C(n,2) - sum_m C(c_m,2), with c_m the count of material m there.
    Needs n >= 2.
    """
    b = _bodies(bodies)
    n = b.shape[0]
    if n < 2:
        raise ValueError(f"mean Hamming distance needs at least 2 bodies, got {n}")
    counts = np.stack([(b == m).sum(axis=0) for m in range(N_MATERIALS)])  # (5, P)
    pairs = n * (n - 1) // 2
    differing = pairs * b.shape[1] - int((counts * (counts - 1) // 2).sum())
    return differing / pairs


def mds(bodies: ArrayLike, fitness: ArrayLike, threshold: float) -> float:
    """Morphological diversity score of one method's high performers on one task.

    MDS = 0.5 * MV + 0.5 * MHD (paper, MDS equation in Sec. "Analysis of morphological diversity"),
    over the robots whose fitness is strictly above `threshold` (the paper: "exceed this threshold");
    see `morphological_variance` and `mean_hamming_distance`. `threshold` is normally
    `high_performer_threshold(...)` of all methods pooled. `bodies` (n, 5, 5) or (n, 25) integer codes
    0..4 and `fitness` (n,) are one method's evaluated robots (all its runs, by the paper's wording).

    Returns NaN, the paper's "NA", when fewer than two robots are high performers.
    """
    b = _bodies(bodies)
    f = _finite_array(fitness, "fitness", ndims=(1,))
    if b.shape[0] != f.shape[0]:
        raise ValueError(f"bodies and fitness disagree on the number of robots: {b.shape[0]} vs {f.shape[0]}")
    t = _finite_scalar(threshold, "threshold")
    hp = b[f > t]
    if hp.shape[0] < 2:
        return float("nan")
    return 0.5 * morphological_variance(hp) + 0.5 * mean_hamming_distance(hp)


def _pool(fitness_pools, name: str) -> np.ndarray:
    if isinstance(fitness_pools, np.ndarray):
        parts = [fitness_pools]
    else:
        try:
            parts = list(fitness_pools)
        except TypeError:
            raise ValueError(f"{name} must be an array or a sequence of arrays") from None
        if len(parts) == 0:
            raise ValueError(f"{name} is empty")
        if all(np.ndim(p) == 0 for p in parts):  # a flat list of numbers
            parts = [np.asarray(parts)]
    flat = []
    for i, p in enumerate(parts):
        a = np.asarray(p, dtype=np.float64).ravel() if np.size(p) else np.zeros(0)
        if a.size and not np.isfinite(a).all():
            raise ValueError(f"{name}[{i}] contains NaN or inf")
        flat.append(a)
    pooled = np.concatenate(flat)
    if pooled.size == 0:
        raise ValueError(f"{name} holds no fitness values")
    return pooled


def high_performer_threshold(fitness_pools, q: float = 0.95) -> float:
    """The q-quantile (default 95%) of the fitnesses of all methods (and runs) pooled for one task.

    `fitness_pools`: one array, or a sequence of arrays of any shapes (e.g. one per method or per
    method-run), all flattened and concatenated. Uses numpy.quantile's default "linear" interpolation
    (type 7); the paper does not state the quantile definition. Robots strictly above it are the high
    performers (`mds`).
    """
    pooled = _pool(fitness_pools, "fitness_pools")
    qv = _finite_scalar(q, "q")
    if not 0.0 <= qv <= 1.0:
        raise ValueError(f"q must lie in [0, 1], got {qv}")
    return float(np.quantile(pooled, qv))


# ----------------------------------------------------------------------------------------- ACR


def estimate_f_star(fitness_pools) -> float:
    """f* estimate for ACR: the best fitness any method and seed found on the task (max of the pool).

    The true optimum of an EvoGym task is unknown; this is a lower bound on it, so ACR values computed
    with it are relative to the best known design, and the method that found it reaches ACR = 1.
    """
    return float(_pool(fitness_pools, "fitness_pools").max())


def acr_curve(best_per_generation: ArrayLike, f_star: float) -> np.ndarray:
    """ACR_tau for tau = 1..K (paper Definition 1, after Chen and He 2021).

    ACR_tau = 1 - (e_tau / e_0)^(1/tau) = 1 - (prod_{k=1..tau} e_k / e_{k-1})^(1/tau),
    e_k = E[f* - f(X_k)],

    where f(X_k) is the best fitness at generation k. `best_per_generation` is (K+1,) for one run or
    (n_runs, K+1), entry 0 being the initial population (generation 0). A running maximum is applied
    along generations first, so per-generation maxima and best-so-far values both give f(X_k) = best
    fitness so far (MISCO's population is the elite set of the pool, which never loses its best). With
    several runs, e_k is the mean over runs of f* - f(X_k) (the expectation in Definition 1).

    `f_star` should be `estimate_f_star` of all methods and seeds (an estimate of the unknown optimum);
    it must be >= every value given, else ValueError.
    Edge cases: e_0 = 0 (the optimum already found at generation 0) -> ACR undefined (0/0), all NaN;
    e_tau = 0 with e_0 > 0 -> ACR_tau = 1 (the optimum found, as the paper states).
    """
    b = _finite_array(best_per_generation, "best_per_generation", ndims=(1, 2))
    if b.shape[-1] < 2:
        raise ValueError(f"best_per_generation needs generations 0..K with K >= 1, got {b.shape[-1]} entries")
    fs = _finite_scalar(f_star, "f_star")
    b = np.maximum.accumulate(b, axis=-1)
    if (b > fs).any():
        raise ValueError(
            f"f_star = {fs} is below the best fitness given ({b.max()}); f_star must be the "
            "best fitness found by any method and seed on the task"
        )
    e = fs - b
    if e.ndim == 2:
        e = e.mean(axis=0)
    K = e.size - 1
    if e[0] == 0.0:
        return np.full(K, np.nan)
    tau = np.arange(1, K + 1, dtype=np.float64)
    return 1.0 - (e[1:] / e[0]) ** (1.0 / tau)


def acr(best_per_generation: ArrayLike, f_star: float) -> float:
    """ACR_K = 1 - (e_K / e_0)^(1/K) at the last generation K; see `acr_curve` for definitions and edge cases."""
    return float(acr_curve(best_per_generation, f_star)[-1])


# ------------------------------------------------------------------------------------------- comparisons
def a12(x: ArrayLike, y: ArrayLike) -> float:
    """Vargha and Delaney's A12: P(X > Y) + P(X = Y) / 2 over every pair (0.5: no effect, 1: X always
    larger). Large effects are about A12 >= 0.71 or <= 0.29."""
    x, y = _finite_array(x, "x"), _finite_array(y, "y")
    if x.size == 0 or y.size == 0:
        raise ValueError("a12 needs at least one value in each sample")
    gt = (x[:, None] > y[None]).mean()
    eq = (x[:, None] == y[None]).mean()
    return float(gt + 0.5 * eq)


def a12_interval(x: ArrayLike, y: ArrayLike, key_seed: int = 0, level: float = 0.95, n: int = 4000):
    """A percentile bootstrap interval for A12 (each sample resampled on its own), as (low, high)."""
    x, y = _finite_array(x, "x"), _finite_array(y, "y")
    rng = np.random.default_rng(key_seed)
    xs = x[rng.integers(0, x.size, size=(n, x.size))]
    ys = y[rng.integers(0, y.size, size=(n, y.size))]
    gt = (xs[:, :, None] > ys[:, None, :]).mean(axis=(1, 2))
    eq = (xs[:, :, None] == ys[:, None, :]).mean(axis=(1, 2))
    lo, hi = np.quantile(gt + 0.5 * eq, ((1 - level) / 2, 1 - (1 - level) / 2))
    return float(lo), float(hi)


def _midranks(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="stable")
    ranks = np.empty(v.size)
    sv = v[order]
    i = 0
    while i < v.size:
        j = i
        while j + 1 < v.size and sv[j + 1] == sv[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def mann_whitney_u(x: ArrayLike, y: ArrayLike, exact_limit: int = 200_000):
    """Two-sided Mann-Whitney U test: (U of x, p). Exact (every split of the pooled midranks, ties
    included) when there are at most `exact_limit` splits, else the normal approximation with the tie
    correction and a continuity correction."""
    import itertools
    import math

    x, y = _finite_array(x, "x"), _finite_array(y, "y")
    n1, n2 = x.size, y.size
    if n1 == 0 or n2 == 0:
        raise ValueError("mann_whitney_u needs at least one value in each sample")
    ranks = _midranks(np.concatenate([x, y]))
    u = float(ranks[:n1].sum() - n1 * (n1 + 1) / 2)
    mean = n1 * n2 / 2
    if math.comb(n1 + n2, n1) <= exact_limit:
        totals = np.array([ranks[list(c)].sum() for c in itertools.combinations(range(n1 + n2), n1)])
        us = totals - n1 * (n1 + 1) / 2
        dev = abs(u - mean)
        p = float(np.mean(np.abs(us - mean) >= dev - 1e-9))
        return u, min(1.0, p)
    _, counts = np.unique(ranks, return_counts=True)
    n = n1 + n2
    var = n1 * n2 / 12 * ((n + 1) - (counts**3 - counts).sum() / (n * (n - 1)))
    if var <= 0:
        return u, 1.0
    z = (abs(u - mean) - 0.5) / math.sqrt(var)
    return u, float(min(1.0, math.erfc(max(z, 0.0) / math.sqrt(2))))


def holm(p_values: ArrayLike) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (same order as given)."""
    p = _finite_array(p_values, "p_values")
    m = p.size
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for i, k in enumerate(order):
        running = max(running, min(1.0, (m - i) * p[k]))
        adjusted[k] = running
    return adjusted


def mean_interval(samples: ArrayLike, level: float = 0.95):
    """(mean, low, high): Student's t interval of the mean over the first axis (e.g. seeds); with one
    sample the interval is the mean itself."""
    import math

    s = np.asarray(samples, np.float64)
    n = s.shape[0]
    mean = s.mean(axis=0)
    if n < 2:
        return mean, mean, mean
    # two-sided t quantiles for small n (level 0.95), else the normal one
    t95 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
    if abs(level - 0.95) > 1e-12:
        raise ValueError("mean_interval supports level=0.95")
    t = t95.get(n, 1.96 + 2.4 / max(n - 1, 1))
    half = t * s.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half
