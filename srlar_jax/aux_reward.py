"""The anchor-sampling kernel and the auxiliary reward of SRL-AR (Section 3.2, Eq. 2).

For each transition of a batch, N anchors are drawn from each bin of B+ and N from B-, by
index, on the device; with phi the current encoder,

    dis(phi, B+) = sum over the bins of B+ and their N anchors of dist(phi(s, a), phi(anchor))
    dis(phi, B-) = sum over the N anchors of B-                of dist(phi(s, a), phi(anchor))
    r_aux = alpha * dis(phi, B-) / (dis(phi, B+) + eps), clipped to [0, max_aux_reward].

The distances of a whole batch to all anchors are one (B, |B+| N + N) matrix. A bin that holds
no candidate contributes nothing (its anchors are masked), as the paper's sum over an empty bin
would. When the whole of B+ (or B-) holds no candidate, Eq. 2 is undefined (a ratio with an
empty sum); r_aux is then 0, not alpha * dis(B-) / eps clipped to the maximum, which would pay
the largest aux reward exactly when nothing in the data is known to be good. As written in the
paper the sums are not averaged, so with |B+| bins r_aux is of the order alpha / |B+| when phi
is equidistant from both sets.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from srlar_jax.abstraction import Distance, distance


class Anchors(NamedTuple):
    """Indices into a candidate pool: `positive` (|B+|, N) and `negative` (N,), with masks
    saying which bins held any candidate."""

    positive: jax.Array
    positive_mask: jax.Array  # (|B+|,) bool
    negative: jax.Array
    negative_mask: jax.Array  # () bool


def sample_anchors(key, bins, valid, num_bins: int, num_positive_bins: int, n: int,
                   negative_valid=None) -> Anchors:
    """N indices per bin of B+ (uniform among the valid candidates in that bin) and N from B-
    (uniform among the candidates in any bin of B- that are valid and, if given,
    `negative_valid`: e.g. replay rows only, as DESIGN.md draws B- from the replay data).
    `bins`, `valid` and `negative_valid` are (M,)."""
    k_pos, k_neg = jax.random.split(key)
    pos_bins = jnp.arange(num_bins - num_positive_bins, num_bins)
    in_bin = (bins[None, :] == pos_bins[:, None]) & valid[None, :]  # (|B+|, M)

    def draw(k, mask):
        logits = jnp.where(mask, 0.0, -jnp.inf)
        # An all -inf row would give an arbitrary index; it is masked out below.
        logits = jnp.where(jnp.any(mask), logits, 0.0)
        return jax.random.categorical(k, logits, shape=(n,))

    positive = jax.vmap(draw)(jax.random.split(k_pos, num_positive_bins), in_bin)
    neg_mask = valid & (bins < num_bins - num_positive_bins)
    if negative_valid is not None:
        neg_mask = neg_mask & negative_valid
    negative = draw(k_neg, neg_mask)
    return Anchors(positive, jnp.any(in_bin, axis=1), negative, jnp.any(neg_mask))


def distance_sums(phi, pos_anchors, pos_mask, neg_anchors, neg_mask, dis: Distance = "euclidean"):
    """(dis(phi, B+), dis(phi, B-)) for a batch phi (B, D), anchors (|B+|, N, D) and (N, D)."""
    p, n, d = pos_anchors.shape
    anchors = jnp.concatenate([pos_anchors.reshape(p * n, d), neg_anchors], axis=0)
    dist = distance(phi[:, None, :], anchors[None, :, :], dis)  # (B, P*N + N)
    weight = jnp.concatenate([jnp.repeat(pos_mask, n), jnp.broadcast_to(neg_mask, (n,))])
    dist = dist * weight
    return jnp.sum(dist[:, : p * n], axis=1), jnp.sum(dist[:, p * n:], axis=1)


def defined(anchors: Anchors) -> jax.Array:
    """Whether Eq. 2 is defined for these anchors: B+ and B- each held a candidate."""
    return jnp.any(anchors.positive_mask) & anchors.negative_mask


def aux_reward(dis_plus, dis_minus, alpha: float, max_reward: float, eps: float = 1e-6,
               anchors: Anchors | None = None):
    """Eq. 2: alpha * dis(., B-) / dis(., B+), clipped to [0, max_reward]. Given the `anchors`
    the distances were summed over, 0 where B+ or B- held no candidate (Eq. 2 undefined)."""
    r = jnp.clip(alpha * dis_minus / (dis_plus + eps), 0.0, max_reward)
    if anchors is not None:
        r = jnp.where(defined(anchors), r, 0.0)
    return r
