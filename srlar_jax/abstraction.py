"""Return-based state-action abstraction (SRL-AR, Section 3.1, Algorithm 1, Eq. 1).

- `episode_returns`: Z^pi(s, a) of every step of a finished episode, the discounted return of
  the rest of the episode, bootstrapped only where the time limit cut it (DESIGN.md, "Returns
  and bins"); `returns_to_go`: the short label, the return within a rollout chunk,
  bootstrapped where the chunk ends.
- `ReturnRange`, `bin_index`, `is_positive`: K equal-width bins over running return extremes
  kept on the device; B+ is the top `num_positive_bins` bins, B- the rest.
- `pair_labels`: y = 1[bin(s1, a1) != bin(s2, a2)] (Algorithm 1).
- `make_contrastive_loss`: the hierarchical contrastive loss of Eq. 1
  (`make_permuted_contrastive_loss`: the same on pairs within one set, encoded once;
  `pairing`: the pairs the retraining step takes, without a shuffle).

These are pure functions, used by the retraining step and importable on their own.
"""

from __future__ import annotations

from typing import Callable, Literal

import jax
import jax.numpy as jnp
from flax import struct

Distance = Literal["euclidean", "cosine"]


def returns_to_go(rewards, terminations, truncations, bootstrap_values, discount: float):
    """Discounted returns-to-go of a time-major chunk (T, ...).

    Z_t = r_t + gamma * (1 - term_t) * next_t, where next_t is the bootstrap value V(s'_t)
    at the chunk's last step or where the time limit truncated the episode (the next row
    then belongs to a new episode), and Z_{t+1} otherwise. `bootstrap_values[t]` is V of the
    true next state of row t.
    """

    def back(z_next, row):
        r, term, trunc, v, last = row
        nxt = jnp.where(last | (trunc > 0), v, z_next)
        z = r + discount * (1.0 - term) * nxt
        return z, z

    last = jnp.zeros(rewards.shape[:1], bool).at[-1].set(True)
    last = last.reshape(last.shape + (1,) * (rewards.ndim - 1))
    last = jnp.broadcast_to(last, rewards.shape)
    _, z = jax.lax.scan(back, jnp.zeros_like(rewards[0]),
                        (rewards, terminations, truncations, bootstrap_values, last),
                        reverse=True)
    return z


def episode_returns(rewards, length, bootstrap, discount: float):
    """Z_k = sum_{i=k}^{n-1} gamma^(i-k) r_i + gamma^(n-k) bootstrap of episodes stored as rows.

    `rewards` (..., L) holds each episode's rewards from its first step, `length` (...) its n
    steps (entries from n on are ignored), `bootstrap` (...) V of its last next state (0 where
    it terminated). Returns (..., L), 0 from n on. Z_k = r_k + gamma Z_{k+1} composed as affine
    maps by a reverse associative scan: log-depth, not L sequential steps."""
    L = rewards.shape[-1]
    k = jnp.arange(L)
    n = jnp.asarray(length)[..., None]
    last = jnp.asarray(rewards + discount * jnp.asarray(bootstrap)[..., None], jnp.float32)
    scale = jnp.where(k < n - 1, jnp.float32(discount), 0.0)  # Z_k = b_k + scale_k Z_{k+1}
    offset = jnp.where(k < n - 1, rewards, jnp.where(k == n - 1, last, 0.0))

    def then(later, earlier):  # the map of `earlier` applied after `later`'s
        return earlier[0] * later[0], earlier[1] + earlier[0] * later[1]

    _, z = jax.lax.associative_scan(then, (jnp.broadcast_to(scale, offset.shape), offset),
                                    reverse=True, axis=offset.ndim - 1)
    return jnp.where(k < n, z, 0.0)


@struct.dataclass
class ReturnRange:
    """Running extremes [R_min, R_max] of the returns seen (anchor set and replay data)."""

    r_min: jax.Array
    r_max: jax.Array

    @classmethod
    def init(cls) -> "ReturnRange":
        return cls(jnp.asarray(jnp.inf), jnp.asarray(-jnp.inf))

    def update(self, z: jax.Array, valid: jax.Array | None = None) -> "ReturnRange":
        valid = jnp.ones(z.shape, bool) if valid is None else valid
        return ReturnRange(jnp.minimum(self.r_min, jnp.min(jnp.where(valid, z, jnp.inf))),
                           jnp.maximum(self.r_max, jnp.max(jnp.where(valid, z, -jnp.inf))))


def bin_index(z, r_min, r_max, num_bins: int):
    """Bin of each return among `num_bins` equal-width bins over [r_min, r_max]; values outside
    go to the end bins; everything is bin 0 while the range is empty or a point."""
    width = (r_max - r_min) / num_bins
    ok = jnp.isfinite(width) & (width > 0)
    idx = jnp.floor((z - r_min) / jnp.where(ok, width, 1.0))
    return jnp.where(ok, jnp.clip(idx, 0, num_bins - 1), 0).astype(jnp.int32)


def is_positive(bins, num_bins: int, num_positive_bins: int):
    """True for the bins of B+ (the top `num_positive_bins` bins)."""
    return bins >= num_bins - num_positive_bins


def positive_edge(r_min, r_max, num_bins: int, num_positive_bins: int):
    """B+'s lower edge: the lowest return that `bin_index` puts in the top
    `num_positive_bins` of `num_bins` bins over [r_min, r_max]."""
    return r_min + (num_bins - num_positive_bins) / num_bins * (r_max - r_min)


def pair_labels(bins1, bins2):
    """y = 1[b(s1, a1) != b(s2, a2)] as float."""
    return (bins1 != bins2).astype(jnp.float32)


def distance(x, y, kind: Distance = "euclidean"):
    """dis(x, y) over the last axis: Euclidean, or cosine distance 1 - <x, y> (unit vectors)."""
    if kind == "euclidean":
        return jnp.sqrt(jnp.maximum(jnp.sum((x - y) ** 2, axis=-1), 1e-12))
    if kind == "cosine":
        return 1.0 - jnp.sum(x * y, axis=-1)
    raise ValueError(f"unknown distance {kind!r}; known: euclidean, cosine")


def _pair_loss(params, discriminator, phi1, phi2, bins1, bins2, pos1, pos2, lambda1, lambda2,
               dis, valid=None):
    w = discriminator.apply(params["discriminator"], phi1, phi2)
    y = pair_labels(bins1, bins2)
    v = jnp.ones(y.shape, jnp.float32) if valid is None else valid.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(v), 1.0)
    discrimination = jnp.sum(v * (w - y) ** 2) / n
    d = distance(phi1, phi2, dis)
    both = v * (pos1 & pos2)
    cross = v * (pos1 ^ pos2)
    pull = jnp.sum(d * both) / jnp.maximum(jnp.sum(both), 1.0)
    push = jnp.sum(d * cross) / jnp.maximum(jnp.sum(cross), 1.0)
    total = discrimination + lambda1 * pull - lambda2 * push
    acc = jnp.sum(v * ((w > 0.5) == (y > 0.5))) / n
    return total, {"encoder/discrimination": discrimination, "encoder/pull": pull,
                   "encoder/push": push, "encoder/w_accuracy": acc}


def make_contrastive_loss(encoder, discriminator, lambda1: float, lambda2: float,
                          dis: Distance = "euclidean") -> Callable:
    """Eq. 1: E[(w(phi1, phi2) - y)^2] + lambda1 dis(phi+, phi+) - lambda2 dis(phi+, phi-).

    The pull term averages over pairs with both members in B+, the push term over pairs with
    exactly one member in B+ (an empty group contributes 0).
    """

    def loss(params, obs1, act1, obs2, act2, bins1, bins2, pos1, pos2):
        """params = {"encoder": ..., "discriminator": ...}; returns (loss, metrics)."""
        phi1 = encoder.apply(params["encoder"], obs1, act1)
        phi2 = encoder.apply(params["encoder"], obs2, act2)
        return _pair_loss(params, discriminator, phi1, phi2, bins1, bins2, pos1, pos2,
                          lambda1, lambda2, dis)

    return loss


def pairing(n: int) -> jax.Array:
    """The pairs (i, pairing(n)[i]) Eq. 1 is taken on for n = 2b rows whose two halves (the
    replay batch, then b anchor-set rows) are each drawn i.i.d.: row i with row i + b//2
    (mod n). The i.i.d. draw already makes every pair of distinct rows a pair of independent
    draws, so no shuffle is needed; this fixed rotation gives the mix a uniform permutation
    gives on average (a quarter of the pairs replay-replay, half across, a quarter anchor-
    anchor, for even b), pairs no row with itself, and uses every row once on each side.
    It replaces a shuffle (`jax.random.permutation` of 8192 rows: two sort rounds), which an
    H200 trace suggests took two sort kernels an update, 6% of SRL-AR's kernel time
    (experiments/results/2026-12-20-h200-session39/; the kernels' source not checked)."""
    b = n // 2
    return (jnp.arange(n) + max(1, b // 2)) % n


def make_permuted_contrastive_loss(encoder, discriminator, lambda1: float, lambda2: float,
                                   dis: Distance = "euclidean") -> Callable:
    """Eq. 1 on the pairs (i, perm[i]) of one set of rows, which is encoded once.

    `loss(params, obs, act, perm, bins, pos)` equals `make_contrastive_loss(...)(params, obs,
    act, obs[perm], act[perm], bins, bins[perm], pos, pos[perm])` (value and gradients) at
    half the encoder work, and returns the rows' embeddings too: (loss, (metrics, phi)).
    """

    def loss(params, obs, act, perm, bins, pos, valid=None):
        """`valid` (optional, per row): pairs with an invalid member (a row not yet labelled)
        are left out."""
        phi = encoder.apply(params["encoder"], obs, act)
        pair_valid = None if valid is None else valid & valid[perm]
        total, metrics = _pair_loss(params, discriminator, phi, phi[perm], bins, bins[perm],
                                    pos, pos[perm], lambda1, lambda2, dis, pair_valid)
        return total, (metrics, phi)

    return loss
