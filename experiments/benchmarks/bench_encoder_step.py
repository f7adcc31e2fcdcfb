"""The encoder's share of a retraining step: Eq. 1's gradient and the batch embedding for
r_aux, computed as before (the pair loss encodes both members of every pair, and the batch is
encoded once more for r_aux) and as now (`make_permuted_contrastive_loss`: the rows encoded
once, the embeddings reused for r_aux), in one process on the same data.

    python3 experiments/benchmarks/bench_encoder_step.py --out $OUT/encoder_step.json    # a GPU
    python experiments/benchmarks/bench_encoder_step.py --batch 1024 --out /tmp/enc.json # CPU

Sizes default to the Ant full preset (batch 4096 plus as many anchor rows; encoder 256x256,
embedding 32). Prints the median time of each and the ratio now / before.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp

from srlar_jax import abstraction, config as config_lib, networks


def main(argv=None):
    r = config_lib.RetrainConfig()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--obs-size", type=int, default=27)
    p.add_argument("--action-size", type=int, default=8)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args(argv)

    enc = networks.Encoder(r.embed_dim, tuple(r.encoder_hidden))
    disc = networks.Discriminator(tuple(r.discriminator_hidden))
    pair = abstraction.make_contrastive_loss(enc, disc, r.lambda1, r.lambda2, r.distance)
    shared = abstraction.make_permuted_contrastive_loss(enc, disc, r.lambda1, r.lambda2, r.distance)
    k = jax.random.split(jax.random.PRNGKey(0), 6)
    n = 2 * a.batch
    obs = jax.random.normal(k[0], (n, a.obs_size))
    act = jax.random.uniform(k[1], (n, a.action_size), minval=-1, maxval=1)
    bins = jax.random.randint(k[2], (n,), 0, r.num_bins)
    pos = abstraction.is_positive(bins, r.num_bins, r.num_positive_bins)
    params = {"encoder": enc.init(k[3], obs[:1], act[:1]),
              "discriminator": disc.init(k[4], jnp.zeros((1, r.embed_dim)),
                                         jnp.zeros((1, r.embed_dim)))}

    @jax.jit
    def before(params, key):
        perm = jax.random.permutation(key, n)
        phi = enc.apply(params["encoder"], obs[: a.batch], act[: a.batch])  # for r_aux
        (v, _), g = jax.value_and_grad(pair, has_aux=True)(
            params, obs, act, obs[perm], act[perm], bins, bins[perm], pos, pos[perm])
        return v, g, phi

    @jax.jit
    def now(params, key):
        perm = jax.random.permutation(key, n)
        (v, (_, phi)), g = jax.value_and_grad(shared, has_aux=True)(params, obs, act, perm, bins, pos)
        return v, g, phi[: a.batch]

    times = {}
    for name, f in (("before", before), ("now", now)):
        jax.block_until_ready(f(params, k[5]))
        ts = []
        for i in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(params, jax.random.fold_in(k[5], i)))
            ts.append(time.perf_counter() - t0)
        times[name] = statistics.median(ts)
    vb, gb, pb = before(params, k[5])
    vn, gn, pn = now(params, k[5])
    max_diff = max(float(jnp.max(jnp.abs(x - y))) for x, y in
                   zip(jax.tree.leaves((vb, gb, pb)), jax.tree.leaves((vn, gn, pn))))
    out = {"device_kind": jax.devices()[0].device_kind, "batch": a.batch,
           "before_ms": 1e3 * times["before"], "now_ms": 1e3 * times["now"],
           "ratio_now_to_before": times["now"] / times["before"],
           "max_abs_difference": max_diff}
    a.out.write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
