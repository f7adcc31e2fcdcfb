# Run from the repository root at ee4cbc1 (before the change): compile of init with and without
# its prefill, then of the training chunk; session 41, 2-core CPU. Output quoted in README.md.
import dataclasses, time, sys, jax
sys.path.insert(0, "experiments")
from _variants import variant_config, variant_trainer
jax.config.update("jax_enable_compilation_cache", False)
for name in ("train_sac",):
    for mr in (None, 0):
        cfg = variant_config(name, "ant", "demo")
        if mr is not None:
            cfg = dataclasses.replace(cfg, min_replay_size=mr)
        tr = variant_trainer(cfg)
        keys = jax.random.split(jax.random.PRNGKey(0), 1)
        f = jax.jit(jax.vmap(tr.init))
        jax.clear_caches(); t = time.perf_counter(); f.lower(keys).compile(); ti = time.perf_counter() - t
        rs = jax.eval_shape(f, keys)
        print(name, "min_replay", cfg.min_replay_size, "n_pre", cfg.prefill_iterations, "init compile", round(ti, 1), flush=True)
    c = jax.jit(jax.vmap(tr.train_chunk), donate_argnums=0)
    jax.clear_caches(); t = time.perf_counter(); c.lower(rs).compile(); print("train_chunk compile", round(time.perf_counter() - t, 1), flush=True)
