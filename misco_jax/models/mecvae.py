"""MEC-VAE, MISCO's task- and position-aware conditional VAE over 5x5 voxel bodies, as pure functions of Flax params.

Architecture and initialisation follow the authors' code (`CVAE.py` in xh621/MISCO; see
docs/evogym.md#mec-vae), not the paper's prose where the two disagree (docs/evogym.md#paper-versus-code):

* task embedding `emb_y` (T x 128, U[0, 1)); Y_t = emb_y[t];
* prior `prior`: 128 -> 128 -> 128 -> 128 -> (loc 128, scale = exp(linear) 128), a diagonal std;
* one position table `emb_x` (5 x 64, U[0, 1)) shared by rows and columns: P_v = [emb_x[row], emb_x[col]];
* per-voxel net `phi`: [H_t, P_v] (256) -> 128 -> 128 -> 128 -> 64;
* `nca`: K = 30 steps of one shared rule 320 -> 64 -> 64 over [up, down, left, right, self], missing
  neighbours are zeros, residual update h <- h + rule(.) (the paper's concatenation form is an option);
* shared output head `output`: 64 -> 128 -> 128 -> 128 -> 5 logits per voxel;
* encoder `encoder`: [one-hot body 125, Y_t 128] (253) -> 128 -> 128 -> 128 -> (loc 128, scale 128).

Every MLP is Linear -> ReLU per hidden layer, then linear output layer(s). Hidden Linear weights and biases
are N(0, 0.001^2) (Pyro's custom_mlp); output layers use PyTorch's default U(+-1/sqrt(fan_in)) for weight
and bias. So an untrained model's logits are nearly the output bias at every voxel, and generation 0 is
close to i.i.d. uniform over the five materials. The SS-VAE leftover `encoder_y` is never used and is
not built. T = 3 gives 322,693 trainable parameters.

Conventions. A body is an int array (..., 5, 5) of materials 0 empty, 1 rigid, 2 soft, 3 horizontal and
4 vertical actuator; flattening is row-major (voxel v = 5 * row + col), and the one-hot code is 125-dim
with material order 0..4 inside each voxel's block of 5. Task ids are int arrays of data (indexes into
emb_y), so a new task mix never recompiles (keep one dtype, e.g. int32, and one batch size per compiled
call); out-of-range ids are clamped by JAX indexing, not checked.

API (all pure; keys explicit; jit/vmap-able; `config` is a leafless pytree, so `jax.jit(f)` takes it as
an ordinary argument and a different config compiles a different program):

    init_params(key, config) -> params
    prior(params, task_ids, config) -> (loc, scale)                  # (n, 128) each
    encode(params, bodies, task_ids, config) -> (loc, scale)         # q(H | X, t)
    decode_logits(params, latents, config) -> (n, 5, 5, 5) float32   # F(NCA(phi([H, P_v])))
    sample_latents(params, key, task_ids, config) -> (n, 128)
    sample_logits(params, key, task_ids, config) -> (n, 5, 5, 5)
    sample_bodies(params, key, task_ids, config) -> (n, 5, 5) int32
    elbo_terms(params, key, bodies, task_ids, config) -> dict of (n,) arrays
    elbo_loss(params, key, bodies, task_ids, config, weights=None) -> scalar, summed over the batch
    make_optimizer(...) -> optax Adam(1e-4, b1 0.95, b2 0.999, eps 1e-8)
    make_update(config, optimizer=None) -> update(params, opt_state, key, bodies, task_ids, weights=None)
    param_count(params); block_param_counts(params) (one-hot encoding: misco_jax.bodies.one_hot)
"""

from __future__ import annotations

import math
from typing import Optional

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

from misco_jax.bodies import NUM_MATERIALS, SHAPE, one_hot

GRID = SHAPE[0]  # the model's grid is the design space's (a square)
NUM_VOXELS = SHAPE[0] * SHAPE[1]
ONEHOT_DIM = NUM_VOXELS * NUM_MATERIALS
HIDDEN_STD = 1e-3
LOG_2PI = math.log(2.0 * math.pi)

VARIANTS = ("nca", "no_nca", "attention")
NCA_UPDATES = ("residual", "concat")
ATTENTION_MASKS = ("code", "local")
KL_ESTIMATORS = ("mc", "analytic")


@struct.dataclass
class MECVAEConfig:
    """Static shape and variant choices of one MEC-VAE (every field is static: a change recompiles).

    variant: "nca" (MISCO), "no_nca" (ablation w/o NCA: logits = output(phi(.)), no compensating
        parameters) or "attention" (ablation w-ATT: `attention_layers` stacked multi-head self-attention
        layers over the 25 voxels, embed 64, `attention_heads` heads, no residual, LayerNorm or
        feed-forward; each layer's output replaces h).
    nca_update: "residual" (as coded, h <- h + rule(nbrs, h)) or "concat" (the paper's eq. 5; see
        `ConcatFuse` for how it is read).
    attention_mask: "code" (as run: the four neighbours are blocked, so a voxel attends to itself and
        to every non-adjacent voxel) or "local" (the paper's intent: itself and its four neighbours).
    condition_encoder: False is the ablation w/o C (encoder input is the 125-dim one-hot only; the
        prior and decoder stay task-conditioned).
    kl: "mc" (as coded: log q - log p at the reparameterised sample) or "analytic" (closed-form Gaussian
        KL, same expectation, lower variance).
    """

    num_tasks: int = struct.field(pytree_node=False, default=3)
    variant: str = struct.field(pytree_node=False, default="nca")
    nca_update: str = struct.field(pytree_node=False, default="residual")
    nca_steps: int = struct.field(pytree_node=False, default=30)
    nca_hidden: tuple = struct.field(pytree_node=False, default=(64,))
    attention_mask: str = struct.field(pytree_node=False, default="code")
    attention_layers: int = struct.field(pytree_node=False, default=3)
    attention_heads: int = struct.field(pytree_node=False, default=2)
    condition_encoder: bool = struct.field(pytree_node=False, default=True)
    kl: str = struct.field(pytree_node=False, default="mc")
    hidden: tuple = struct.field(pytree_node=False, default=(128, 128, 128))
    task_dim: int = struct.field(pytree_node=False, default=128)
    latent_dim: int = struct.field(pytree_node=False, default=128)
    pos_dim: int = struct.field(pytree_node=False, default=64)
    voxel_dim: int = struct.field(pytree_node=False, default=64)

    def __post_init__(self):
        choices = {
            "variant": VARIANTS,
            "nca_update": NCA_UPDATES,
            "attention_mask": ATTENTION_MASKS,
            "kl": KL_ESTIMATORS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"MECVAEConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in (
            "num_tasks",
            "nca_steps",
            "attention_layers",
            "attention_heads",
            "task_dim",
            "latent_dim",
            "pos_dim",
            "voxel_dim",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"MECVAEConfig.{name} must be a positive integer, got {value!r}")
        if self.voxel_dim % self.attention_heads:
            raise ValueError("MECVAEConfig.attention_heads must divide voxel_dim")
        for name in ("hidden", "nca_hidden"):
            sizes = tuple(getattr(self, name))
            if any(not isinstance(s, int) or isinstance(s, bool) or s <= 0 for s in sizes):
                raise ValueError(f"MECVAEConfig.{name} must be positive integers, got {sizes!r}")
            object.__setattr__(self, name, sizes)  # lists would make the config unhashable
        object.__setattr__(self, "condition_encoder", bool(self.condition_encoder))


# ----------------------------------------------------------------------------------------------------------
# Layers


def _hidden_init(key, shape, dtype=jnp.float32):
    del dtype  # params stay float32 even though the package enables x64
    return HIDDEN_STD * jax.random.normal(key, shape, jnp.float32)


def _torch_default_init(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        del dtype
        return jax.random.uniform(key, shape, jnp.float32, -bound, bound)

    return init


def _unit_uniform(key, shape, dtype=jnp.float32):
    del dtype
    return jax.random.uniform(key, shape, jnp.float32)


def _zeros(key, shape, dtype=jnp.float32):
    del key, dtype
    return jnp.zeros(shape, jnp.float32)


class Linear(nn.Module):
    """x @ kernel + bias with the reference's init: N(0, 1e-3^2) for hidden layers, else torch's default."""

    features: int
    hidden: bool = False

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel0 = bias0 = None
        if self.is_initializing():
            # Kernel and bias share one distribution, so one draw serves both: each random draw is a
            # separate threefry program, and they dominate the init compile time.
            init = _hidden_init if self.hidden else _torch_default_init(fan_in)
            draw = init(self.make_rng("params"), (fan_in + 1, self.features))
            kernel0, bias0 = draw[:-1], draw[-1]
        kernel = self.param("kernel", lambda _: kernel0)
        bias = self.param("bias", lambda _: bias0)
        return x @ kernel + bias


class MLP(nn.Module):
    """custom_mlp: Linear -> ReLU per hidden layer, then one linear output or two heads (loc, exp scale)."""

    hidden: tuple
    out: int
    two_heads: bool = False

    @nn.compact
    def __call__(self, x):
        for i, width in enumerate(self.hidden):
            x = nn.relu(Linear(width, hidden=True, name=f"hidden_{i}")(x))
        if self.two_heads:
            return Linear(self.out, name="loc")(x), jnp.exp(Linear(self.out, name="scale")(x))
        return Linear(self.out, name="out")(x)


def neighbour_stack(h: jnp.ndarray) -> jnp.ndarray:
    """(..., 5, 5, C) -> (..., 5, 5, 5C): [up, down, left, right, self] per voxel, zeros off the grid.

    up = (row - 1, col), down = (row + 1, col), left = (row, col - 1), right = (row, col + 1), the order
    of the reference's shift matrices."""
    pad = [(0, 0)] * (h.ndim - 3) + [(1, 1), (1, 1), (0, 0)]
    p = jnp.pad(h, pad)
    up = p[..., :-2, 1:-1, :]
    down = p[..., 2:, 1:-1, :]
    left = p[..., 1:-1, :-2, :]
    right = p[..., 1:-1, 2:, :]
    return jnp.concatenate([up, down, left, right, h], axis=-1)


class ConcatFuse(nn.Module):
    """The paper's concatenation update, read as a skip connection fused back to the state size.

    Eq. 5 writes h^{k+1} = Concat(MLP(h^k, h_nbr^k), h^k). Taken literally the state grows by 64 at each
    of the K = 30 steps, which cannot be run by one *shared* rule (its input width would change every
    step) and contradicts the fixed-size "steady state" H_v that the shared output head reads. We read
    the Concat as a DenseNet-style skip: h^{k+1} = W [MLP(h^k, h_nbr^k), h^k] + b with one shared
    W (2C x C), so the state stays C = 64 wide (8,256 extra parameters for C = 64).

    The message rows of W and b get torch's default init; the skip rows start as the identity, so the
    update starts out as the residual form. A random skip block would shrink h by ~0.4 per step, so
    after 30 steps nothing of h^0 (and so of the task latent) would reach the output head at init."""

    @nn.compact
    def __call__(self, message, h):
        c = h.shape[-1]
        default = _torch_default_init(2 * c)

        def kernel_init(key, shape, dtype=jnp.float32):
            return jnp.concatenate([default(key, (c, c)), jnp.eye(c, dtype=jnp.float32)], axis=0)

        kernel = self.param("kernel", kernel_init, (2 * c, c))
        bias = self.param("bias", default, (c,))
        return jnp.concatenate([message, h], axis=-1) @ kernel + bias


class NCAStep(nn.Module):
    """One NCA step, h (..., 5, 5, C) -> h; `nn.scan` shares its parameters over the K steps."""

    hidden: tuple
    update: str

    @nn.compact
    def __call__(self, h, _):
        message = MLP(self.hidden, h.shape[-1], name="rule")(neighbour_stack(h))
        if self.update == "residual":
            return h + message, None
        return ConcatFuse(name="fuse")(message, h), None


def attention_allowed(kind: str) -> jnp.ndarray:
    """(25, 25) bool, True where voxel i may attend to voxel j (torch's attn_mask is the negation).

    "code": the mask the authors ran. Their boolean mask is True exactly at the four neighbours and
    torch reads True as *blocked*, so a voxel sees itself and every non-adjacent voxel.
    "local": the paper's intent, itself and its four neighbours."""
    v = jnp.arange(NUM_VOXELS)
    row, col = v // GRID, v % GRID
    adjacent = (jnp.abs(row[:, None] - row[None, :]) + jnp.abs(col[:, None] - col[None, :])) == 1
    if kind == "code":
        return ~adjacent
    if kind == "local":
        return adjacent | jnp.eye(NUM_VOXELS, dtype=bool)
    raise ValueError(f"unknown attention mask {kind!r}")


class TorchMultiheadAttention(nn.Module):
    """Self-attention with torch.nn.MultiheadAttention's parameters and init (batch_first, no dropout).

    in_proj (E x 3E, xavier-uniform on torch's 3E x E weight; bias 0) and out_proj (E x E, torch's
    default Linear init; bias 0): 4E^2 + 4E parameters, 16,640 for E = 64."""

    num_heads: int

    @nn.compact
    def __call__(self, x, allowed):
        e = x.shape[-1]
        d = e // self.num_heads
        bound = math.sqrt(6.0 / (e + 3 * e))

        def xavier(key, shape, dtype=jnp.float32):
            return jax.random.uniform(key, shape, jnp.float32, -bound, bound)

        w_in = self.param("in_proj_kernel", xavier, (e, 3 * e))
        b_in = self.param("in_proj_bias", _zeros, (3 * e,))
        w_out = self.param("out_proj_kernel", _torch_default_init(e), (e, e))
        b_out = self.param("out_proj_bias", _zeros, (e,))
        q, k, v = jnp.split(x @ w_in + b_in, 3, axis=-1)
        split_heads = lambda t: t.reshape(t.shape[:-1] + (self.num_heads, d))  # noqa: E731
        q, k, v = split_heads(q), split_heads(k), split_heads(v)
        scores = jnp.einsum("...qhd,...khd->...hqk", q, k) / math.sqrt(d)
        # Every row allows at least the voxel itself, so no row is all -inf.
        weights = jax.nn.softmax(jnp.where(allowed, scores, -jnp.inf), axis=-1)
        out = jnp.einsum("...hqk,...khd->...qhd", weights, v).reshape(x.shape)
        return out @ w_out + b_out


class MECVAE(nn.Module):
    """The Flax module behind the pure functions below; methods take float32 inputs."""

    config: MECVAEConfig

    def setup(self):
        c = self.config
        self.emb_y = self.param("emb_y", _unit_uniform, (c.num_tasks, c.task_dim))
        self.emb_x = self.param("emb_x", _unit_uniform, (GRID, c.pos_dim))
        self.prior = MLP(c.hidden, c.latent_dim, two_heads=True)
        self.phi = MLP(c.hidden, c.voxel_dim)
        if c.variant == "nca":
            scanned = nn.scan(NCAStep, variable_broadcast="params", split_rngs={"params": False}, length=c.nca_steps)
            self.nca = scanned(hidden=c.nca_hidden, update=c.nca_update)
        elif c.variant == "attention":
            self.attention = [TorchMultiheadAttention(c.attention_heads) for _ in range(c.attention_layers)]
        self.output = MLP(c.hidden, NUM_MATERIALS)
        self.encoder = MLP(c.hidden, c.latent_dim, two_heads=True)

    def embed_task(self, task_ids):
        return jnp.take(self.emb_y, task_ids, axis=0)

    def prior_dist(self, task_ids):
        return self.prior(self.embed_task(task_ids))

    def encode(self, onehot, task_ids):
        x = onehot
        if self.config.condition_encoder:
            x = jnp.concatenate([onehot, self.embed_task(task_ids)], axis=-1)
        return self.encoder(x)

    def decode(self, latents):
        c = self.config
        batch = latents.shape[:-1]
        v = jnp.arange(NUM_VOXELS)
        pos = jnp.concatenate([self.emb_x[v // GRID], self.emb_x[v % GRID]], axis=-1)  # (25, 2 * pos_dim)
        x = jnp.concatenate(
            [
                jnp.broadcast_to(latents[..., None, :], batch + (NUM_VOXELS, c.latent_dim)),
                jnp.broadcast_to(pos, batch + pos.shape),
            ],
            axis=-1,
        )
        h = self.phi(x)  # (..., 25, voxel_dim)
        if c.variant == "nca":
            h, _ = self.nca(h.reshape(batch + (GRID, GRID, c.voxel_dim)), None)
            h = h.reshape(batch + (NUM_VOXELS, c.voxel_dim))
        elif c.variant == "attention":
            allowed = attention_allowed(c.attention_mask)
            for layer in self.attention:
                h = layer(h, allowed)
        return self.output(h).reshape(batch + (GRID, GRID, NUM_MATERIALS))

    def __call__(self, onehot, task_ids, eps):
        loc, scale = self.encode(onehot, task_ids)
        self.prior_dist(task_ids)
        return self.decode(loc + scale * eps)


# ----------------------------------------------------------------------------------------------------------
# Pure-function API


def init_params(key, config: MECVAEConfig):
    """Fresh parameters (a dict pytree of float32 arrays) drawn with the reference's initialisation."""
    onehot = jnp.zeros((1, ONEHOT_DIM), jnp.float32)
    task_ids = jnp.zeros((1,), jnp.int32)
    eps = jnp.zeros((1, config.latent_dim), jnp.float32)
    return MECVAE(config).init({"params": key}, onehot, task_ids, eps)["params"]


def _apply(params, config, method, *args):
    return MECVAE(config).apply({"params": params}, *args, method=method)


def prior(params, task_ids, config: MECVAEConfig):
    """p(H_t | t) = N(loc, diag(scale^2)) for task ids (n,): returns (loc, scale), each (n, latent_dim)."""
    return _apply(params, config, MECVAE.prior_dist, jnp.asarray(task_ids))


def encode(params, bodies, task_ids, config: MECVAEConfig):
    """q(H | X, t) for bodies (n, 5, 5) int and task ids (n,): returns (loc, scale), each (n, latent_dim).

    With config.condition_encoder False (ablation w/o C) the task ids are ignored."""
    return _apply(params, config, MECVAE.encode, one_hot(bodies), jnp.asarray(task_ids))


def decode_logits(params, latents, config: MECVAEConfig):
    """Per-voxel material logits (n, 5, 5, 5) float32 for task latents H (n, latent_dim)."""
    return _apply(params, config, MECVAE.decode, jnp.asarray(latents, jnp.float32))


def sample_latents(params, key, task_ids, config: MECVAEConfig):
    """One H_t ~ p(H | t) per entry of task_ids (n,), by reparameterisation: (n, latent_dim) float32."""
    loc, scale = prior(params, task_ids, config)
    return loc + scale * jax.random.normal(key, loc.shape, jnp.float32)


def sample_logits(params, key, task_ids, config: MECVAEConfig):
    """Logits (n, 5, 5, 5) of p(X | H_t) at one prior latent per robot (`key` draws only the latents)."""
    return decode_logits(params, sample_latents(params, key, task_ids, config), config)


def sample_bodies(params, key, task_ids, config: MECVAEConfig):
    """Ancestral samples, (n, 5, 5) int32 materials 0..4, one robot per entry of task_ids (n,).

    H_t ~ p(H | t), then each voxel ~ Categorical(softmax(logits_v)) independently given H_t: no
    temperature, no argmax, no validity repair (the EDA loop filters). The latents are drawn with the
    first half of split(key), so sample_logits(params, split(key)[0], ...) gives the logits used."""
    key_latent, key_voxels = jax.random.split(key)
    logits = sample_logits(params, key_latent, task_ids, config)
    return jax.random.categorical(key_voxels, logits, axis=-1).astype(jnp.int32)


def _normal_logpdf(x, loc, scale):
    z = (x - loc) / scale
    return jnp.sum(-0.5 * z * z - jnp.log(scale) - 0.5 * LOG_2PI, axis=-1)


def elbo_terms(params, key, bodies, task_ids, config: MECVAEConfig):
    """Per-robot ELBO pieces, each (n,) float32, with one reparameterised latent h ~ q(H | x, t) each.

    log_px = sum_v log softmax(logits_v)[x_v], log_p = log p(h | t), log_q = log q(h | x, t),
    kl = log_q - log_p ("mc", as coded) or the closed-form KL(q || p) ("analytic"), elbo = log_px - kl.
    Pyro's loss also holds the observed uniform task prior, log p(t) = -log T per robot; it has no
    gradient and is left out."""
    model = MECVAE(config)
    variables = {"params": params}
    onehot = one_hot(bodies)
    task_ids = jnp.asarray(task_ids)
    q_loc, q_scale = model.apply(variables, onehot, task_ids, method=MECVAE.encode)
    p_loc, p_scale = model.apply(variables, task_ids, method=MECVAE.prior_dist)
    h = q_loc + q_scale * jax.random.normal(key, q_loc.shape, jnp.float32)
    logits = model.apply(variables, h, method=MECVAE.decode)
    log_softmax = jax.nn.log_softmax(logits.reshape(logits.shape[:-3] + (NUM_VOXELS, NUM_MATERIALS)), axis=-1)
    log_px = jnp.sum(onehot.reshape(log_softmax.shape) * log_softmax, axis=(-2, -1))
    log_p = _normal_logpdf(h, p_loc, p_scale)
    log_q = _normal_logpdf(h, q_loc, q_scale)
    if config.kl == "mc":
        kl = log_q - log_p
    else:
        kl = jnp.sum(
            jnp.log(p_scale / q_scale) + (q_scale**2 + (q_loc - p_loc) ** 2) / (2.0 * p_scale**2) - 0.5, axis=-1
        )
    return {"log_px": log_px, "log_p": log_p, "log_q": log_q, "kl": kl, "elbo": log_px - kl}


def elbo_loss(params, key, bodies, task_ids, config: MECVAEConfig, weights: Optional[jnp.ndarray] = None):
    """Negative ELBO summed (not averaged) over the batch, as Pyro's differentiable_loss gives it.

    bodies (n, 5, 5) int, task_ids (n,) int. `weights` (n,), optional, multiplies each robot's term:
    0/1 masks let a loop with a growing training batch keep one static batch shape."""
    elbo = elbo_terms(params, key, bodies, task_ids, config)["elbo"]
    if weights is not None:
        elbo = jnp.asarray(weights, jnp.float32) * elbo
    return -jnp.sum(elbo)


def make_optimizer(
    learning_rate: float = 1e-4, b1: float = 0.95, b2: float = 0.999, eps: float = 1e-8
) -> optax.GradientTransformation:
    """The reference's optimiser: Adam, lr 1e-4, betas (0.95, 0.999), eps 1e-8, no decay, no clipping."""
    return optax.adam(learning_rate, b1=b1, b2=b2, eps=eps)


def make_update(config: MECVAEConfig, optimizer: Optional[optax.GradientTransformation] = None):
    """A pure step update(params, opt_state, key, bodies, task_ids, weights=None) -> (params, opt_state, loss).

    One gradient step of elbo_loss; jit it once (the closure holds no arrays) and call it per VAE
    update. opt_state comes from optimizer.init(params), with the same optimizer passed here."""
    optimizer = make_optimizer() if optimizer is None else optimizer

    def update(params, opt_state, key, bodies, task_ids, weights=None):
        loss, grads = jax.value_and_grad(elbo_loss)(params, key, bodies, task_ids, config, weights)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return update


def param_count(params) -> int:
    """Number of trainable scalars in a params pytree."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))


def block_param_counts(params) -> dict:
    """Trainable scalars per top-level block; emb_y and emb_x are reported together as "embeddings"."""
    counts = {}
    for name, sub in params.items():
        if name in ("emb_y", "emb_x"):
            block = "embeddings"
        elif name.startswith("attention_"):
            block = "attention"
        else:
            block = name
        counts[block] = counts.get(block, 0) + param_count(sub)
    return counts
