"""The trainer: the whole run as compiled JAX, over vmapped envs and vmapped seeds.

    train = make_train(config)          # pure function of a PRNG key
    run_state, metrics = jax.jit(train)(key)
    jax.jit(jax.vmap(train))(keys)      # several seeds in one program

One *iteration* steps every env `unroll_length` times with the current policy, writes the
transitions into the device replay buffer, samples `grad_updates_per_iteration` batches at
once and scans the SAC update over them. A *chunk* is `iterations_per_chunk` iterations
(a `lax.scan`) followed by an evaluation; the host sees the run only between chunks (progress,
metrics CSV, checkpoints). `make_trainer` exposes `init` and `run_chunk` for that loop; the CLI
is `python -m srlar_jax.train` (see `main`).
"""

from __future__ import annotations

import collections
import dataclasses
import os
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from flax import struct
from jax.sharding import Mesh

from srlar_jax import envs, parallel, replay, retrain, sero as sero_lib
from srlar_jax.config import Config
from srlar_jax.replay import BufferState, ReplayBuffer, Transition
from srlar_jax.sac import SAC, SACState, make_sac

# Python-side trace counts of the compiled functions: a test checks that a chunk is traced
# once, i.e. nothing recompiles after the first chunk.
TRACE_COUNTS: collections.Counter = collections.Counter()


@struct.dataclass
class EpisodeStats:
    """Running sums of the current episode, per env."""

    ret: jax.Array  # return with the phase's reward (OOD-zeroed in recovery)
    true_ret: jax.Array  # return with the task reward
    length: jax.Array

    @classmethod
    def zeros(cls, n):
        z = jnp.zeros(n)
        return cls(z, z, z)


@struct.dataclass
class RunState:
    """Everything one seed's run carries between chunks."""

    sac: SACState
    buffer: BufferState
    env_state: State  # batched over num_envs
    episodes: EpisodeStats
    env_steps: jax.Array  # int32: env steps taken so far (prefill included)
    key: jax.Array
    retrain: Any = None  # retrain.RetrainState in phase "recover", else None
    sero: Any = None  # sero.SeroState for method "sero" (both phases), else None


class Stages(NamedTuple):
    """The pieces of one training iteration, as `run_chunk` calls them (one seed), for timing
    each apart (experiments/profile_step.py)."""
    collect: Callable  # (sac_state, env_state, episodes, start, key) -> (env_state, episodes, trs, finished)
    store: Callable  # (sac_state, rstate, sstate, buf, trs, key) -> (sac_state, rstate, sstate, buf)
    sample: Callable  # (buf, key) -> grad_updates_per_iteration batches, stacked
    update: Callable  # (sac_state, rstate, batch, key) -> (sac_state, rstate, metrics): one step
    updates: Callable  # (sac_state, rstate, batches, key) -> ((sac_state, rstate), metrics): an iteration's


class Trainer(NamedTuple):
    config: Config
    env: envs.RecoveryEnv
    sac: SAC
    buffer: ReplayBuffer
    init: Callable[[jax.Array], RunState]  # one seed
    run_chunk: Callable[[RunState], tuple[RunState, dict]]  # one seed
    evaluate: Callable[[SACState, jax.Array], dict]
    retrainer: retrain.Retrainer | None
    mesh: Mesh | None = None  # the device mesh the functions are laid out for
    stages: Stages | None = None
    # run_chunk in two parts: (RunState) -> (RunState, training metrics, evaluation key) and
    # (SACState, key) -> evaluation metrics; one seed each.
    train_chunk: Callable[[RunState], tuple[RunState, dict, jax.Array]] | None = None
    evaluate_chunk: Callable[[SACState, jax.Array], dict] | None = None


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)])
                   ).astype(jnp.float32)


def make_trainer(config: Config, initial_networks: dict | None = None,
                 mesh: Mesh | None = None) -> Trainer:
    """Builds the pure per-seed functions of a run of `config`.

    `mesh` (`parallel.make_mesh`) splits the env batch, the buffer and the batches over its
    "data" axis (sharding constraints in the functions; see `compiled_seed_functions`); None
    is one device.

    `initial_networks` (a tree as `checkpoint.load_pretrained` returns: policy, critics,
    log-alpha, normaliser) replaces the fresh networks of every seed: a warm start. Optimiser
    states start fresh and the buffer is prefilled with random actions as in a new run.
    `retrain.reset_temperature` leaves the log-alpha out (alpha starts at sac.init_alpha).
    Method "sero" retrains as SeRO does: only the policy (and its normaliser) is loaded, unless
    `retrain.sero.load_critic`, and `initial_networks["sero_variance_max"]` (the training
    phase's m_j) is required. `initial_networks["anchor_set"]` (optional, a
    `retrain.AnchorSet` saved beside pi_pre) replaces the anchor rollout at init."""
    env = envs.make(config.env, config.phase, config.episode_length)
    obs_size = env.observation_size
    recover = config.phase == "recover"
    if recover and initial_networks is None:
        raise ValueError("phase 'recover' retrains the pretrained policy pi_pre: pass its "
                         "networks as initial_networks (see checkpoint.load_pretrained)")
    r = config.retrain
    use_sero = r.method == "sero"
    initial_networks = dict(initial_networks or {}) or None
    variance_max = initial_networks.pop("sero_variance_max", None) if initial_networks else None
    anchor_set = initial_networks.pop("anchor_set", None) if initial_networks else None
    if recover and use_sero:
        if variance_max is None:
            raise ValueError("method 'sero' retrains a dropout actor trained with "
                             "`--phase train --retrain.method sero`: initial_networks lacks "
                             "its 'sero_variance_max'")
        keep = ["policy_params", "normalizer"] + (
            ["q_params", "target_q_params"] if r.sero.load_critic else [])
        initial_networks = {k: initial_networks[k] for k in keep}
    elif recover and r.reset_temperature:
        initial_networks.pop("log_alpha", None)
    kl_beta = r.kl_beta if recover and r.uses_kl else 0.0
    sac = make_sac(obs_size, env.action_size, dataclasses.replace(
        config.sac, kl_beta=kl_beta, kl_where=r.kl_where, kl_start_update=r.kl_start_update,
        actor_dropout=r.sero.dropout if use_sero else 0.0,
        consolidation_coef=r.sero.consol_coef if recover and use_sero else 0.0))
    sero = sero_lib.make_sero(r.sero, sac) if use_sero else None
    retrainer = (retrain.make_retrainer(config, envs.make(config.env, "train", config.episode_length),
                                        sac, anchor_set) if recover else None)
    label_returns = recover and config.retrain.uses_aux_reward
    shards = config.data_shards
    buffer = ReplayBuffer(config.buffer_size, shards)
    shard_data = lambda tree, axis=0: parallel.constrain(mesh, tree, axis)  # noqa: E731
    n_envs = config.num_envs
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    def example_transition():
        z = jnp.zeros(())
        return Transition(jnp.zeros(obs_size), jnp.zeros(env.action_size), z,
                          jnp.zeros(obs_size), z, z, z, z, z, z)

    def env_step(env_state: State, episodes: EpisodeStats, start: State, action):
        """Steps all envs, records transitions with the true next obs, resets finished envs to
        their start state and returns the finished episodes' sums."""
        nstate = v_step(env_state, action)
        tr = envs.transition(env_state, action, nstate)
        ep = EpisodeStats(episodes.ret + nstate.reward,
                          episodes.true_ret + nstate.metrics["true_reward"], episodes.length + 1)
        done = nstate.done > 0
        finished = {"episodes": done.sum(), "return": jnp.sum(ep.ret * done),
                    "true_return": jnp.sum(ep.true_ret * done),
                    "length": jnp.sum(ep.length * done),
                    "returned": jnp.sum(nstate.info["returned"] * done)}
        nstate = shard_data(envs.reset_where_done(done, start, nstate))
        ep = jax.tree.map(lambda x: jnp.where(done, 0.0, x), ep)
        return nstate, ep, tr, finished

    repeat = config.prefill_action_repeat

    def collect(sac_state, env_state, episodes, start, key, random_actions: bool, held=None):
        """`unroll_length` steps of every env, by the policy or uniform random actions (each
        held for `prefill_action_repeat` steps of its episode; `held` carries the actions
        being held from one call to the next). Returns the last actions too."""
        def one(carry, k):
            env_state, episodes, held = carry
            if random_actions:
                action = jax.random.uniform(k, (n_envs, env.action_size), minval=-1, maxval=1)
                if repeat > 1:
                    fresh = (env_state.info["steps"] % repeat) == 0
                    action = jnp.where(fresh[:, None], action, held)
            else:
                action = sac.policy(sac_state.policy_params, sac_state.normalizer,
                                    env_state.obs, k)
            env_state, episodes, tr, fin = env_step(env_state, episodes, start, action)
            return (env_state, episodes, action), (tr, fin)

        keys = jax.random.split(key, config.unroll_length)
        held = jnp.zeros((n_envs, env.action_size)) if held is None else held
        (env_state, episodes, held), (trs, fins) = jax.lax.scan(
            one, (env_state, episodes, held), keys)
        return env_state, episodes, trs, jax.tree.map(jnp.sum, fins), held

    def store(sac_state, rstate, sstate, buf, trs, key, prefill=False):
        """Labels a time-major chunk with its returns-to-go or SeRO's uncertainties (where the
        method needs them), updates the normaliser and inserts the chunk into the buffer.

        SeRO's training phase records its variance map m_j from the first training iteration
        on, not in the `prefill`: there the actions are random, the networks fresh, and the
        normaliser unsettled (after the first batch of near-identical reset observations
        some input stds are ~1e-6, so the next inputs are huge). On a CPU Ant run every m_j
        was set in the prefill and never raised after it (median 151); the shipped SeRO Ant,
        trained before this rule, has a median m_j of 321, while its own states reach at most
        0.07 of m_j, which held u(s) near 0.05 out of distribution
        (experiments/results/2026-12-13-retrain/README.md, run 9)."""
        if use_sero and recover:
            trs = sero.label(sstate, sac_state, trs, key)
        elif use_sero and not prefill:
            sstate = sero.observe(sstate, sac_state, trs.obs, key)
        if label_returns:
            trs = retrainer.label_returns(sac_state, rstate, trs)
            rstate = retrainer.observe_returns(rstate, trs)
        trs = shard_data(replay.shard_rows(trs, shards))
        if config.sac.normalize_observations and not (recover and config.retrain.freeze_normalizer):
            sac_state = sac_state.replace(normalizer=sac_state.normalizer.update(trs.obs))
        return sac_state, rstate, sstate, buffer.add(buf, trs)

    def sgd_step(carry, xs, train_encoder=True):
        (sac_state, rstate), (batch, key) = carry, xs
        if recover:
            sac_state, rstate, m = retrainer.update(sac_state, rstate, batch, key, train_encoder)
        else:
            with jax.named_scope("sac_update"):
                sac_state, m = sac.update(sac_state, batch, key)
        if use_sero and recover:
            m = {**m, "sero/uncertainty": jnp.mean(batch.uncertainty)}
        return (sac_state, rstate), m

    every = config.retrain.encoder_update_every if recover and config.retrain.uses_aux_reward else 1

    def updates(sac_state, rstate, batches, key):
        """The iteration's grad_updates_per_iteration steps on `batches` (stacked), the encoder
        stepping on the first of every `retrain.encoder_update_every`; returns the new states
        and each metric averaged over the steps that report it."""
        g = config.grad_updates_per_iteration
        keys = jax.random.split(key, g)
        if every == 1:
            carry, m = jax.lax.scan(sgd_step, (sac_state, rstate), (batches, keys))
            return carry, jax.tree.map(jnp.mean, m)

        def group(carry, xs):
            head, tail = jax.tree.map(lambda x: x[0], xs), jax.tree.map(lambda x: x[1:], xs)
            carry, m_head = sgd_step(carry, head)
            carry, m_tail = jax.lax.scan(lambda c, x: sgd_step(c, x, train_encoder=False),
                                         carry, tail)
            # Every step reports SAC's and r_aux's metrics; only the head, the encoder's.
            m = {k: (v + jnp.sum(m_tail[k], axis=0)) / every if k in m_tail else v
                 for k, v in m_head.items()}
            return carry, m

        grouped = jax.tree.map(lambda x: x.reshape(g // every, every, *x.shape[1:]),
                               (batches, keys))
        carry, m = jax.lax.scan(group, (sac_state, rstate), grouped)
        return carry, jax.tree.map(jnp.mean, m)

    def init(key) -> RunState:
        """Fresh networks and envs, and a buffer prefilled with random-action transitions."""
        k_sac, k_env, k_pre, k_ret, key = jax.random.split(key, 5)
        sac_state = sac.init(k_sac)
        if initial_networks is not None:
            # The loaded policy is also pi_pre, the frozen reference of the KL term (Eq. 3).
            sac_state = sac_state.replace(
                **initial_networks,
                reference_policy_params=initial_networks["policy_params"],
                reference_normalizer=initial_networks["normalizer"])
        rstate = retrainer.init(sac_state, k_ret) if recover else None
        sstate = sero.init(variance_max) if use_sero else None
        start = shard_data(v_reset(jax.random.split(k_env, n_envs)))
        buf = buffer.init(example_transition())
        buf = buf.replace(data=shard_data(buf.data))

        def prefill(carry, k):
            sac_state, rstate, sstate, buf, env_state, episodes, held = carry
            k_col, k_store = jax.random.split(k)
            env_state, episodes, trs, _, held = collect(sac_state, env_state, episodes, start,
                                                        k_col, random_actions=True, held=held)
            sac_state, rstate, sstate, buf = store(sac_state, rstate, sstate, buf, trs, k_store,
                                                   prefill=True)
            return (sac_state, rstate, sstate, buf, env_state, episodes, held), None

        carry = (sac_state, rstate, sstate, buf, start, EpisodeStats.zeros(n_envs),
                 jnp.zeros((n_envs, env.action_size)))
        n_pre = config.prefill_iterations
        if n_pre:
            carry, _ = jax.lax.scan(prefill, carry, jax.random.split(k_pre, n_pre))
        sac_state, rstate, sstate, buf, env_state, _, _ = carry
        steps = jnp.asarray(n_pre * config.steps_per_iteration, jnp.int32)
        return RunState(sac_state, buf, env_state, EpisodeStats.zeros(n_envs), steps, key, rstate,
                        sstate)

    def evaluate(sac_state: SACState, key) -> dict:
        """Deterministic-policy episodes from fresh resets; recovery figures included."""
        n = config.num_eval_envs
        state = shard_data(jax.vmap(env.reset)(jax.random.split(key, n)))
        zero = jnp.zeros(n)
        init = dict(alive=jnp.ones(n, bool), ret=zero, true_ret=zero, length=zero, vel=zero,
                    returned=state.info["returned"] > 0, steps_to_return=zero)

        def one(carry, k):
            state, acc = carry
            # The key only draws a dropout actor's masks (SeRO evaluates with dropout on).
            action = sac.policy(sac_state.policy_params, sac_state.normalizer, state.obs, k,
                                deterministic=True)
            nstate = shard_data(jax.vmap(env.step)(state, action))
            alive = acc["alive"]
            now_returned = nstate.info["returned"] > 0
            first_return = alive & now_returned & ~acc["returned"]
            acc = dict(
                alive=alive & (nstate.done == 0),
                ret=acc["ret"] + alive * nstate.reward,
                true_ret=acc["true_ret"] + alive * nstate.metrics["true_reward"],
                length=acc["length"] + alive,
                vel=acc["vel"] + alive * nstate.metrics["forward_velocity"],
                returned=acc["returned"] | (alive & now_returned),
                steps_to_return=jnp.where(first_return, acc["length"] + 1, acc["steps_to_return"]),
            )
            return (nstate, acc), None

        k_act = jax.random.split(jax.random.fold_in(key, 1), config.episode_length)
        (_, acc), _ = jax.lax.scan(one, (state, init), k_act)
        returned = acc["returned"].astype(jnp.float32)
        return {
            "eval/return": jnp.mean(acc["ret"]),
            "eval/return_std": jnp.std(acc["ret"]),
            "eval/true_return": jnp.mean(acc["true_ret"]),
            "eval/episode_length": jnp.mean(acc["length"]),
            "eval/forward_velocity": jnp.mean(acc["vel"] / jnp.maximum(acc["length"], 1)),
            "eval/returned_fraction": jnp.mean(returned),
            "eval/steps_to_return": jnp.sum(acc["steps_to_return"] * returned)
            / jnp.maximum(jnp.sum(returned), 1.0),
        }

    def sample(buf, key):
        g, b = config.grad_updates_per_iteration, config.batch_size
        return shard_data(buffer.sample(buf, key, b, num_batches=g), axis=1)

    def iteration(carry, _):
        rs, start = carry
        key, k_col, k_sample, k_upd, k_store = jax.random.split(rs.key, 5)
        # The scopes name the stages in a profile's kernels (experiments/trace_chunk.py).
        with jax.named_scope("collect"):
            env_state, episodes, trs, fin, _ = collect(rs.sac, rs.env_state, rs.episodes,
                                                       start, k_col, random_actions=False)
        with jax.named_scope("store"):
            sac_state, rstate, sstate, buf = store(rs.sac, rs.retrain, rs.sero, rs.buffer, trs,
                                                   k_store)
        with jax.named_scope("sample"):
            batches = sample(buf, k_sample)
        with jax.named_scope("updates"):
            (sac_state, rstate), step_metrics = updates(sac_state, rstate, batches, k_upd)
        rs = RunState(sac_state, buf, env_state, episodes,
                      rs.env_steps + config.steps_per_iteration, key, rstate, sstate)
        return (rs, start), (step_metrics, fin)

    def train_chunk(rs: RunState) -> tuple[RunState, dict, jax.Array]:
        """`run_chunk` without its evaluation: `iterations_per_chunk` iterations; returns the
        new state, the training metrics and the key the chunk's evaluation draws from."""
        TRACE_COUNTS["run_chunk"] += 1
        key, k_start, k_eval = jax.random.split(rs.key, 3)
        # Finished envs restart from these states; drawn anew each chunk for diversity.
        start = shard_data(v_reset(jax.random.split(k_start, n_envs)))
        (rs, _), (sac_m, fin) = jax.lax.scan(iteration, (rs.replace(key=key), start), None,
                                             length=config.iterations_per_chunk)
        fin = jax.tree.map(jnp.sum, fin)
        n_ep = jnp.maximum(fin["episodes"], 1)
        # SAC's metrics get a sac/ prefix; the retraining step's are already namespaced.
        metrics = {(k if "/" in k else f"sac/{k}"): jnp.mean(v) for k, v in sac_m.items()}
        metrics.update({
            "env_steps": rs.env_steps,
            "train/episodes": fin["episodes"],
            "train/return": fin["return"] / n_ep,
            "train/true_return": fin["true_return"] / n_ep,
            "train/episode_length": fin["length"] / n_ep,
            # Over the episodes that ended in this chunk (README: it swings with the bursts of
            # synchronized time-limit truncations; unfinished episodes are not counted).
            "train/returned_fraction": fin["returned"] / n_ep,
            # NaN / inf guard, checked on the device: a flag per quantity, read by the host
            # once per chunk with the other metrics (no sync per step).
            "nonfinite/networks": 1.0 - _all_finite((rs.sac.policy_params, rs.sac.q_params,
                                                     rs.sac.log_alpha)),
            "nonfinite/losses": 1.0 - _all_finite(sac_m),
        })
        return rs, metrics, k_eval

    def evaluate_chunk(sac_state: SACState, key) -> dict:
        """The chunk's evaluation (`evaluate`) and its non-finite flag."""
        TRACE_COUNTS["evaluate"] += 1
        metrics = evaluate(sac_state, key)
        metrics["nonfinite/eval_return"] = 1.0 - _all_finite(metrics["eval/return"])
        return metrics

    def run_chunk(rs: RunState) -> tuple[RunState, dict]:
        """`iterations_per_chunk` iterations then one evaluation; returns flat scalar metrics.
        The same as `train_chunk` then `evaluate_chunk`, which the CLI compiles as two programs
        (`compiled_chunk_parts`) so that the evaluation's compile need not delay training."""
        rs, metrics, k_eval = train_chunk(rs)
        metrics.update(evaluate_chunk(rs.sac, k_eval))
        return rs, metrics

    def update(sac_state, rstate, batch, key):
        (sac_state, rstate), m = sgd_step((sac_state, rstate), (batch, key))
        return sac_state, rstate, m

    stages = Stages(
        lambda sac_state, env_state, episodes, start, key: collect(
            sac_state, env_state, episodes, start, key, random_actions=False)[:4],
        store, sample, update, updates)
    return Trainer(config, env, sac, buffer, init, run_chunk, evaluate, retrainer, mesh, stages,
                   train_chunk, evaluate_chunk)


def make_train(config: Config, initial_networks: dict | None = None
               ) -> Callable[[jax.Array], tuple[RunState, dict]]:
    """A pure `train(key) -> (final RunState, metrics stacked over chunks)` for one seed."""
    trainer = make_trainer(config, initial_networks)

    def train(key):
        rs = trainer.init(key)
        return jax.lax.scan(lambda rs, _: trainer.run_chunk(rs), rs, None,
                            length=config.num_chunks)

    return train


def memory_estimate(config: Config) -> dict[str, int]:
    """Bytes the run's largest arrays take on the device, from shapes alone (nothing is
    allocated): the replay buffers and the env states (running, restart and evaluation
    batches), over all seeds. Networks, batches and XLA's scratch space come on top."""
    env = envs.make(config.env, config.phase, config.episode_length)
    nbytes = lambda tree: sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
                              for x in jax.tree.leaves(tree))
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    # One buffer row is what the trainer stores: envs.transition of a step.
    row = nbytes(jax.eval_shape(lambda s: envs.transition(s, jnp.zeros(env.action_size), s),
                                state))
    per_env = nbytes(state)
    buffer = config.buffer_size * row * config.num_seeds
    env_states = per_env * (2 * config.num_envs + config.num_eval_envs) * config.num_seeds
    return {"replay_buffer": buffer, "env_states": env_states, "total": buffer + env_states}


def device_memory_limit() -> tuple[int | None, str]:
    """(bytes, where from) the first device offers: the allocator's limit on a GPU/TPU, the
    machine's physical memory on a CPU; None when neither can be read."""
    d = jax.devices()[0]
    try:
        stats = d.memory_stats() or {}
    except Exception:
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{d.device_kind} memory"
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "physical memory"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def seed_keys(config: Config, mesh: Mesh | None = None) -> jax.Array:
    """The seeds' PRNG keys; with a mesh, laid out over its "seeds" axis (a multi-host jit
    takes global arrays only)."""
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds)
    return keys if mesh is None else parallel.global_array(keys, parallel.seeds_sharding(mesh))


def place(trainer: Trainer, run_state: RunState) -> RunState:
    """A (host or device) seeds-batched RunState on the devices as `compiled_seed_functions`
    lays it out: e.g. a restored checkpoint, before its first chunk."""
    if trainer.mesh is None:
        return jax.tree.map(jnp.asarray, run_state)
    shardings = parallel.run_state_shardings(trainer.mesh, run_state)
    return jax.tree.map(parallel.global_array, run_state, shardings)


def seed_layout(trainer: Trainer):
    """(the seeds' sharding, the RunState's shardings) on the trainer's mesh; (None, None)
    without one. Pass it to `compiled_seed_functions` and `compiled_chunk_parts` to build both
    from one trace of init."""
    mesh = trainer.mesh
    if mesh is None:
        return None, None
    shape = jax.eval_shape(jax.vmap(trainer.init, spmd_axis_name="seeds"),
                           jax.ShapeDtypeStruct((trainer.config.num_seeds, 2), jnp.uint32))
    return parallel.seeds_sharding(mesh), parallel.run_state_shardings(mesh, shape)


def _jit_over_seeds(trainer: Trainer, fn, in_shardings, out_shardings, donate=()):
    """fn vmapped over seeds and jitted; on the trainer's mesh with those shardings, the seeds'
    axis named "seeds" for the functions' sharding constraints."""
    if trainer.mesh is None:
        return jax.jit(jax.vmap(fn), donate_argnums=donate)
    return jax.jit(jax.vmap(fn, spmd_axis_name="seeds"), in_shardings=in_shardings,
                   out_shardings=out_shardings, donate_argnums=donate)


def compiled_seed_functions(trainer: Trainer, layout=None):
    """init and run_chunk vmapped over seeds and jitted; the run state is donated.

    With the trainer's mesh the run state is laid out by
    `parallel.run_state_shardings` (seeds over "seeds"; envs and buffer rows over "data") and
    stays so from chunk to chunk. `layout`: `seed_layout(trainer)`, if already at hand."""
    keys, state = layout or seed_layout(trainer)
    return (_jit_over_seeds(trainer, trainer.init, keys, state),
            _jit_over_seeds(trainer, trainer.run_chunk, (state,), (state, keys), donate=0))


def compiled_chunk_parts(trainer: Trainer, layout=None):
    """`Trainer.train_chunk` and `Trainer.evaluate_chunk` vmapped over seeds and jitted, laid out
    as `compiled_seed_functions` lays out the chunk (the run state donated to the first). The
    two together compute what its chunk does, in two programs: the evaluation's (a second MJX
    rollout, about a third of the chunk's compile) can compile while training runs."""
    keys, state = layout or seed_layout(trainer)
    return (_jit_over_seeds(trainer, trainer.train_chunk, (state,), (state, keys, keys),
                            donate=0),
            _jit_over_seeds(trainer, trainer.evaluate_chunk,
                            (None if state is None else state.sac, keys), keys))


def main(argv=None):  # pragma: no cover - thin wrapper, tested through a subprocess
    from srlar_jax import cli
    return cli.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
