"""Networks (flax) and the tanh-squashed Gaussian policy distribution.

- `Actor`: MLP -> (mean, log_std) of a diagonal Gaussian; actions are tanh of a sample.
- `TwinCritic`: two independent Q MLPs evaluated in one vmapped module; output (..., 2).
- `RunningStats`: running mean / variance of observations (Welford, merged per batch).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

LOG_2 = 0.6931471805599453


class MLP(nn.Module):
    """ReLU MLP. With `dropout_rate` > 0 (SeRO's actor), dropout follows every hidden layer and
    is active unless `deterministic`; the parameter tree does not depend on it."""

    hidden: Sequence[int]
    out: int
    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, x, deterministic: bool = True, return_features: bool = False):
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
            if self.dropout_rate > 0:
                x = nn.Dropout(self.dropout_rate, deterministic=deterministic)(x)
        y = nn.Dense(self.out)(x)
        return (y, x) if return_features else y


class Actor(nn.Module):
    """Gaussian policy head: returns (mean, log_std), log_std clipped to [min, max]; with
    `return_features`, also the last hidden layer's output (after its dropout), which SeRO's
    uncertainty is computed from. Dropout needs an rng named "dropout" when not
    `deterministic`."""

    action_size: int
    hidden: Sequence[int] = (256, 256)
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, obs, deterministic: bool = True, return_features: bool = False):
        out, features = MLP(self.hidden, 2 * self.action_size, self.dropout_rate)(
            obs, deterministic, return_features=True)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
        return (mean, log_std, features) if return_features else (mean, log_std)


class TwinCritic(nn.Module):
    """Q(s, a) of two independently initialised MLPs; output shape (..., 2)."""

    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        q = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                    in_axes=None, out_axes=-1, axis_size=2)(self.hidden, 1)(x)
        return q[..., 0, :]


# --- tanh-squashed diagonal Gaussian ---------------------------------------------------------


def gaussian_log_prob(u, mean, log_std):
    """log N(u; mean, exp(log_std)^2), summed over the last axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def tanh_log_det_jacobian(u):
    """sum log(1 - tanh(u)^2), computed stably as 2 (log 2 - u - softplus(-2u))."""
    return jnp.sum(2.0 * (LOG_2 - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def sample_tanh_gaussian(key, mean, log_std):
    """(action, log_prob) of a = tanh(u), u ~ N(mean, std^2), by the change of variables."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), tanh_gaussian_log_prob(u, mean, log_std)


def tanh_gaussian_log_prob(u, mean, log_std):
    """log-density of the action tanh(u) under the tanh-squashed N(mean, std^2), given the
    pre-tanh value u (SeRO evaluates pi_theta at pi_orig's pre-tanh samples)."""
    return gaussian_log_prob(u, mean, log_std) - tanh_log_det_jacobian(u)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q):
    """KL(N_p || N_q) of diagonal Gaussians, summed over the last axis. Equal to the KL of the
    tanh-squashed distributions, since tanh is a bijection."""
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mahal = ((mean_p - mean_q) * jnp.exp(-log_std_q)) ** 2
    return jnp.sum(0.5 * (var_ratio + mahal - 1.0) - (log_std_p - log_std_q), axis=-1)


# --- observation normalisation ---------------------------------------------------------------


@struct.dataclass
class RunningStats:
    count: jax.Array
    mean: jax.Array
    m2: jax.Array  # sum of squared deviations

    @classmethod
    def init(cls, size: int) -> "RunningStats":
        return cls(jnp.zeros(()), jnp.zeros(size), jnp.zeros(size))

    def update(self, x: jax.Array) -> "RunningStats":
        """Merges a batch `x` (..., size) into the statistics (Chan et al.'s parallel rule)."""
        x = x.reshape(-1, x.shape[-1])
        n = jnp.asarray(x.shape[0], jnp.float32)
        b_mean = jnp.mean(x, axis=0)
        b_m2 = jnp.sum((x - b_mean) ** 2, axis=0)
        count = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / count
        m2 = self.m2 + b_m2 + delta**2 * self.count * n / count
        return RunningStats(count, mean, m2)

    @property
    def std(self) -> jax.Array:
        var = self.m2 / jnp.maximum(self.count, 1.0)
        return jnp.clip(jnp.sqrt(var), 1e-6, 1e6)

    def normalize(self, x: jax.Array) -> jax.Array:
        """(x - mean) / std; the identity until statistics exist."""
        has = self.count > 0
        return jnp.where(has, (x - self.mean) / self.std, x)


# --- state-action abstraction (SRL-AR, Eq. 1) --------------------------------------------------


class Encoder(nn.Module):
    """phi(s, a): an MLP to an L2-normalised embedding, so every distance is at most 2 and the
    push term of Eq. 1 cannot diverge (DESIGN.md, "Encoder and loss")."""

    embed_dim: int = 32
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs, action):
        z = MLP(self.hidden, self.embed_dim)(jnp.concatenate([obs, action], axis=-1))
        return z / jnp.maximum(jnp.linalg.norm(z, axis=-1, keepdims=True), 1e-6)


class Discriminator(nn.Module):
    """w(phi1, phi2) in [0, 1]: the predicted probability that the two pairs' returns fall in
    different bins. Symmetric in its arguments (features |phi1 - phi2| and phi1 * phi2)."""

    hidden: Sequence[int] = (64,)

    @nn.compact
    def __call__(self, phi1, phi2):
        x = jnp.concatenate([jnp.abs(phi1 - phi2), phi1 * phi2], axis=-1)
        return jax.nn.sigmoid(MLP(self.hidden, 1)(x)[..., 0])
