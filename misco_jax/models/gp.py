"""Gaussian-process regression for BO as pure JAX functions: Matérn-5/2 kernel, padded posterior, evidence, EI.

What GPyOpt's `GPModel` does for EvoGym's BO (docs/evogym.md#bo), rewritten:

* GPRegression with an isotropic Matérn-5/2 kernel (variance 1, lengthscale 1 at creation) and Gaussian
  noise started at 0.01 Var(Y) and bounded to [1e-9, 1e6]; zero prior mean on standardised targets;
* hyper-parameters (variance, lengthscale, noise) refitted after every batch by maximising the log
  marginal likelihood from the previous optimum plus random restarts (GPyOpt: L-BFGS-B, 5 restarts,
  1000 iterations; here optax's L-BFGS with a zoom line search, the same bounds on iterations and
  restarts, a gradient-norm tolerance; see `fit`);
* predictions return the latent mean and, as GPyOpt's `predict(with_noise=True)` does by default, the
  variance *including* the noise, clipped below at 1e-10;
* expected improvement for minimisation with a jitter, as GPyOpt's `AcquisitionEI`.

The training set has a fixed capacity N with a mask, so adding data never changes a shape: padded rows
get an identity block in the covariance and a zero target, which leaves the posterior and the evidence
of the real rows unchanged. Hyper-parameters live as `theta` (3,) float64 in the optimiser's space:
(log variance, log lengthscale, z) with log noise = log lo + (log hi - log lo) sigmoid(z), so the noise
bound holds without clipping (GPy bounds it with a logistic in linear space)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax
import optax.tree_utils as otu
from flax import struct

from misco_jax.sim.numerics import with_x64

NOISE_BOUNDS = (1e-9, 1e6)  # GPyOpt: Gaussian_noise.constrain_bounded(1e-9, 1e6)
NOISE_INIT_FACTOR = 0.01  # GPyOpt: noise_var = 0.01 * Y.var() at model creation
MIN_VARIANCE = 1e-10  # GPyOpt clips predictive variances (and EI's std) at 1e-10
_LOG_LO, _LOG_HI = math.log(NOISE_BOUNDS[0]), math.log(NOISE_BOUNDS[1])
_SQRT5 = math.sqrt(5.0)


# ------------------------------------------------------------------------------------------- parameters
@with_x64
def hyperparameters(theta):
    """(variance, lengthscale, noise) from theta (..., 3)."""
    theta = jnp.asarray(theta, jnp.float64)
    log_noise = _LOG_LO + (_LOG_HI - _LOG_LO) * jax.nn.sigmoid(theta[..., 2])
    return jnp.exp(theta[..., 0]), jnp.exp(theta[..., 1]), jnp.exp(log_noise)


@with_x64
def make_theta(variance, lengthscale, noise):
    """theta (..., 3) from positive hyper-parameters; the noise is clipped into NOISE_BOUNDS."""
    noise = jnp.clip(jnp.asarray(noise, jnp.float64), NOISE_BOUNDS[0] * (1 + 1e-9), NOISE_BOUNDS[1] * (1 - 1e-9))
    u = (jnp.log(noise) - _LOG_LO) / (_LOG_HI - _LOG_LO)
    return jnp.stack(
        [
            jnp.log(jnp.asarray(variance, jnp.float64) * jnp.ones_like(noise)),
            jnp.log(jnp.asarray(lengthscale, jnp.float64) * jnp.ones_like(noise)),
            jnp.log(u) - jnp.log1p(-u),
        ],
        axis=-1,
    )


@with_x64
def initial_theta(y, mask):
    """GPyOpt's creation values: variance 1, lengthscale 1, noise 0.01 Var(y) over the real rows."""
    _, var = _masked_moments(y, mask)
    return make_theta(1.0, 1.0, NOISE_INIT_FACTOR * var)


@with_x64
def random_theta(key, shape=()):
    """Restart points drawn as GPy's `randomize` does, N(0, 1) in each parameter's optimiser space:
    variance and lengthscale = softplus(N(0, 1)) (GPy's Logexp); z ~ N(0, 1) for the noise, which in this
    log-space logistic gives a noise spread around 3e-2 (GPy's linear-space logistic would start it near
    1e6 sigmoid(z), ~5e5)."""
    z = jax.random.normal(key, tuple(shape) + (3,), jnp.float64)
    return jnp.concatenate([jnp.log(jax.nn.softplus(z[..., :2])), z[..., 2:]], axis=-1)


# ------------------------------------------------------------------------------------------- data
def _masked_moments(y, mask):
    m = jnp.asarray(mask, jnp.float64)
    n = jnp.maximum(m.sum(), 1.0)
    mean = jnp.sum(m * y) / n
    var = jnp.sum(m * (y - mean) ** 2) / n  # numpy's ddof=0, as GPyOpt's normalize uses Y.std()
    return mean, var


@with_x64
def standardize(y, mask):
    """(y_std, mean, std) over the real rows, padding set to 0. Like GPyOpt's 'stats' normalisation a
    zero std only centres."""
    y = jnp.asarray(y, jnp.float64)
    mean, var = _masked_moments(y, mask)
    std = jnp.sqrt(var)
    y_std = (y - mean) / jnp.where(std > 0, std, 1.0)
    return jnp.where(mask, y_std, 0.0), mean, std


# ------------------------------------------------------------------------------------------- kernel
@with_x64
def sq_distances(x1, x2):
    """Squared Euclidean distances (n1, n2) between rows."""
    x1, x2 = jnp.asarray(x1, jnp.float64), jnp.asarray(x2, jnp.float64)
    d2 = jnp.sum(x1**2, -1)[:, None] + jnp.sum(x2**2, -1)[None, :] - 2.0 * x1 @ x2.T
    return jnp.maximum(d2, 0.0)


@with_x64
def matern52(x1, x2, variance, lengthscale):
    """Isotropic Matérn-5/2: v (1 + sqrt5 r + 5/3 r^2) exp(-sqrt5 r), r = |x1 - x2| / l."""
    d2 = sq_distances(x1, x2)
    positive = d2 > 0
    # sqrt's gradient is infinite at 0 although the kernel's is finite: keep 0 out of the sqrt
    r = jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0) / lengthscale
    return variance * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r**2) * jnp.exp(-_SQRT5 * r)


def _train_covariance(theta, x, mask):
    variance, lengthscale, noise = hyperparameters(theta)
    k = matern52(x, x, variance, lengthscale)
    both = mask[:, None] & mask[None, :]
    eye = jnp.eye(x.shape[0], dtype=jnp.float64)
    return jnp.where(both, k + noise * eye, eye), k


# ------------------------------------------------------------------------------------------- posterior
@struct.dataclass
class Posterior:
    """The factorised GP on a padded training set: x (N, D), mask (N,), chol (N, N) lower, alpha (N,)."""

    theta: jnp.ndarray
    x: jnp.ndarray
    mask: jnp.ndarray
    chol: jnp.ndarray
    alpha: jnp.ndarray


@with_x64
def posterior(theta, x, y, mask) -> Posterior:
    """Cholesky factor of K + noise I on the real rows and alpha = (K + noise I)^-1 y."""
    x, mask = jnp.asarray(x, jnp.float64), jnp.asarray(mask, bool)
    y = jnp.where(mask, jnp.asarray(y, jnp.float64), 0.0)
    cov, _ = _train_covariance(theta, x, mask)
    chol = jnp.linalg.cholesky(cov)
    alpha = jax.scipy.linalg.cho_solve((chol, True), y)
    return Posterior(theta=jnp.asarray(theta, jnp.float64), x=x, mask=mask, chol=chol, alpha=alpha)


@with_x64
def predict(post: Posterior, xs, include_noise: bool = True):
    """Posterior mean (M,) and variance (M,) at xs (M, D); the variance adds the noise when
    include_noise (GPyOpt's default) and is clipped at 1e-10."""
    variance, lengthscale, noise = hyperparameters(post.theta)
    ks = jnp.where(post.mask[None, :], matern52(xs, post.x, variance, lengthscale), 0.0)  # (M, N)
    mean = ks @ post.alpha
    v = jax.scipy.linalg.solve_triangular(post.chol, ks.T, lower=True)  # (N, M)
    var = variance - jnp.sum(v**2, axis=0) + jnp.where(include_noise, noise, 0.0)
    return mean, jnp.maximum(var, MIN_VARIANCE)


@with_x64
def train_mean_min(post: Posterior):
    """min over the real rows of the posterior mean at the training inputs (GPyOpt's get_fmin)."""
    variance, lengthscale, _ = hyperparameters(post.theta)
    mean = jnp.where(post.mask[None, :], matern52(post.x, post.x, variance, lengthscale), 0.0) @ post.alpha
    return jnp.min(jnp.where(post.mask, mean, jnp.inf))


@with_x64
def log_marginal_likelihood(theta, x, y, mask):
    """log p(y | x, theta) of the real rows: -1/2 y^T alpha - sum log diag L - n/2 log 2 pi."""
    post = posterior(theta, x, y, mask)
    y = jnp.where(post.mask, jnp.asarray(y, jnp.float64), 0.0)
    n = jnp.sum(post.mask)
    # the identity block of the padding adds log 1 = 0 to the determinant and 0 to the quadratic form
    return -0.5 * jnp.dot(y, post.alpha) - jnp.sum(jnp.log(jnp.diagonal(post.chol))) - 0.5 * n * math.log(2.0 * math.pi)


# ------------------------------------------------------------------------------------------- fitting
def _lbfgs(fun, theta0, max_iters: int, tol: float):
    """Minimise fun from theta0 with optax's L-BFGS until |grad| < tol or max_iters steps."""
    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(fun)

    def step(carry):
        theta, state = carry
        value, grad = value_and_grad(theta, state=state)
        updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=fun)
        return optax.apply_updates(theta, updates), state

    def running(carry):
        _, state = carry
        count = otu.tree_get(state, "count")
        grad = otu.tree_get(state, "grad")
        return (count == 0) | ((count < max_iters) & (otu.tree_norm(grad) >= tol))

    theta, _ = jax.lax.while_loop(running, step, (theta0, opt.init(theta0)))
    return theta


def batch_restarts_default() -> bool:
    """Run independent fits side by side (vmap) off the CPU, one after another (lax.map) on it.

    jaxlib's CPU Cholesky kernel splits a batch over XLA's intra-op thread pool and waits for the
    pieces from inside a pool thread; when two such batched calls run at once (as in a vmapped L-BFGS
    with its line search) every pool thread can end up waiting and the program deadlocks. With jaxlib
    0.10 on the 2-core development machine a vmapped 8-restart fit hung every time (all threads idle,
    two of them in `CholeskyFactorizationKernel`), whatever --xla_cpu_multi_thread_eigen, async
    dispatch or OPENBLAS_NUM_THREADS; the same fit under lax.map never did."""
    return jax.default_backend() != "cpu"


def over_batch(fn, xs, batched: bool):
    """fn mapped over the leading axis of xs: vmap when batched, else a sequential lax.map."""
    return jax.vmap(fn)(xs) if batched else jax.lax.map(fn, xs)


@with_x64
def fit(
    key,
    theta_start,
    x,
    y,
    mask,
    *,
    restarts: int = 5,
    max_iters: int = 1000,
    tol: float = 1e-5,
    batched: bool | None = None,
):
    """Maximise the log marginal likelihood: L-BFGS from theta_start and from restarts - 1 random points
    (GPy's optimize_restarts also keeps the current parameters as its first start). Returns (theta, lml)
    of the best finite result; theta_start itself is kept if every run fails (a failed Cholesky gives NaN).
    batched: run the restarts side by side (default: off the CPU only, see batch_restarts_default)."""
    x, mask = jnp.asarray(x, jnp.float64), jnp.asarray(mask, bool)
    y = jnp.asarray(y, jnp.float64)
    batched = batch_restarts_default() if batched is None else batched

    def neg_lml(theta):
        return -log_marginal_likelihood(theta, x, y, mask)

    starts = jnp.concatenate([jnp.asarray(theta_start, jnp.float64)[None], random_theta(key, (restarts - 1,))], axis=0)
    ends = over_batch(lambda t: _lbfgs(neg_lml, t, max_iters, tol), starts, batched)
    thetas = jnp.concatenate([starts[:1], ends], axis=0)
    lml = over_batch(lambda t: log_marginal_likelihood(t, x, y, mask), thetas, batched)
    lml = jnp.where(jnp.isfinite(lml) & jnp.all(jnp.isfinite(thetas), axis=-1), lml, -jnp.inf)
    best = jnp.argmax(lml)
    return thetas[best], lml[best]


# ------------------------------------------------------------------------------------------- acquisition
@with_x64
def expected_improvement(mean, std, fmin, jitter: float = 0.01):
    """EI for minimisation, as GPyOpt's AcquisitionEI: s (u Phi(u) + phi(u)), u = (fmin - m - jitter) / s,
    with s clipped at 1e-10."""
    std = jnp.maximum(std, MIN_VARIANCE)
    u = (fmin - mean - jitter) / std
    return std * (u * jax.scipy.stats.norm.cdf(u) + jax.scipy.stats.norm.pdf(u))
