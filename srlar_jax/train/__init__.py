"""The trainer: the whole run as compiled JAX, over vmapped envs and vmapped seeds.

    train = make_train(config)          # pure function of a PRNG key
    run_state, metrics = jax.jit(train)(key)
    jax.jit(jax.vmap(train))(keys)      # several seeds in one program

One *iteration* steps every env `unroll_length` times with the current policy, writes the
transitions into the device replay buffer, samples `grad_updates_per_iteration` batches at
once and scans the SAC update over them. A *chunk* is `iterations_per_chunk` iterations
(a `lax.scan`) followed by an evaluation; the host sees the run only between chunks (progress,
metrics CSV, checkpoints). `make_trainer` exposes `init` and `run_chunk` for that loop; the CLI
is `python -m srlar_jax.train` (`__main__.py` runs `cli.main`). The CLI starts a run with
`start` (no physics) and runs the replay prefill as the chunk program's first call
(`run_chunk(rs, prefill)` with a traced flag), so the physics step and the update are compiled
once, in one program.
"""

from __future__ import annotations

import collections
import functools
import os
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from srlar_jax import envs, methods, parallel, replay, retrain, sero as sero_lib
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


def finished_sums(ep: EpisodeStats, done: jax.Array, returned: jax.Array) -> dict:
    """Sums over the envs whose episode ended (`done`) of their episode's figures: the count,
    the returns, the length and whether the agent had returned to the normal env."""
    return {"episodes": done.sum(), "return": jnp.sum(ep.ret * done),
            "true_return": jnp.sum(ep.true_ret * done), "length": jnp.sum(ep.length * done),
            "returned": jnp.sum(returned * done)}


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
    sero: Any = None  # the method plug-in's state: sero.SeroState for method "sero", else None


class Stages(NamedTuple):
    """The pieces of one training iteration, as `run_chunk` calls them (one seed), for timing
    each apart (experiments/benchmarks/profile_step.py)."""
    collect: Callable  # (sac_state, env_state, episodes, start, key) -> (env_state, episodes, trs, finished)
    store: Callable  # (sac_state, rstate, sstate, buf, trs, key) -> (sac_state, rstate, sstate, buf)
    sample: Callable  # (buf, key) -> grad_updates_per_iteration batches, stacked
    update: Callable  # (sac_state, rstate, batch, key) -> (sac_state, rstate, metrics): one step
    updates: Callable  # (sac_state, rstate, batches, key) -> ((sac_state, rstate), metrics): an iteration's


class Trainer(NamedTuple):
    """A run's pure per-seed functions (`make_trainer`). A run is `start(key)` (no physics),
    then `run_chunk(rs, True)` (the replay prefill), then `run_chunk(rs)` per chunk; `init`
    is the first two together. `run_chunk` is `train_chunk` then `evaluate_chunk`, which the
    CLI compiles apart; `compiled_seed_functions` and `compiled_chunk_parts` vmap them over
    seeds, `make_train` scans them into one function of a key. `train_chunk_riding` is
    `train_chunk` evaluating the incoming policy beside its envs (`compiled_chunk_riding`)."""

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
    # init without its prefill (no physics): the CLI's start, the prefill then run by the
    # chunk's own program (`train_chunk(rs, prefill=True)`).
    start: Callable[[jax.Array], RunState] | None = None
    # train_chunk with the incoming policy's evaluation stepped beside its envs:
    # (RunState) -> (RunState, training metrics, evaluation metrics of the incoming policy).
    train_chunk_riding: Callable[[RunState], tuple[RunState, dict, dict]] | None = None


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)])
                   ).astype(jnp.float32)


class EvaluationParts(NamedTuple):
    """The chunk's evaluation in pieces, for an evaluation that rides along the next chunk's
    training (`Trainer.train_chunk_riding`): `reset(key) -> (env states, sums)`, `init(env
    states) -> sums`, `action_keys(key)` (one per step), `actor(sac_state) -> act(obs, k)`,
    `fold(sums, action, next state) -> (sums, None)`, `summary(sums) -> metrics`;
    `envs.rollout` of these is `evaluate`."""

    reset: Callable
    init: Callable
    action_keys: Callable
    actor: Callable
    fold: Callable
    summary: Callable


def make_evaluation_parts(config: Config, env: envs.RecoveryEnv, sac: SAC,
                          shard_data: Callable = lambda tree: tree
                          ) -> tuple[EvaluationParts, Callable]:
    """`EvaluationParts` of `num_eval_envs` deterministic episodes of `episode_length` steps
    from fresh resets, and `skipped() -> the metrics, all zero` (a chunk without an
    evaluation). The keys are `envs.rollout`'s."""
    n = config.num_eval_envs

    def actor(sac_state: SACState):
        def act(obs, k):
            # The key only draws a dropout actor's masks (SeRO evaluates with dropout on).
            return sac.policy(sac_state.policy_params, sac_state.normalizer, obs, k,
                              deterministic=True)
        return act

    def fold(acc, action, nstate):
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
        return acc, None

    def sums(alive, returned) -> dict:
        """The per-episode sums before the first step (all zero but these two)."""
        zero = jnp.zeros(n)
        return dict(alive=alive, ret=zero, true_ret=zero, length=zero, vel=zero,
                    returned=returned, steps_to_return=zero)

    def init(state):
        return sums(jnp.ones(n, bool), state.info["returned"] > 0)

    def reset(key):
        state = shard_data(jax.vmap(env.reset)(jax.random.split(key, n)))
        return state, init(state)

    def action_keys(key):
        return jax.random.split(jax.random.fold_in(key, 1), config.episode_length)

    def summary(acc: dict) -> dict:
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

    def skipped() -> dict:
        no = jnp.zeros(n, bool)
        return summary(sums(no, no))

    return EvaluationParts(reset, init, action_keys, actor, fold, summary), skipped


def make_evaluation(config: Config, env: envs.RecoveryEnv, sac: SAC,
                    shard_data: Callable = lambda tree: tree) -> tuple[Callable, Callable]:
    """The chunk's evaluation: `num_eval_envs` deterministic episodes of `episode_length` steps
    from fresh resets. Returns (`evaluate(sac_state, key) -> metrics`, `skipped() -> the
    same metrics, all zero`: a chunk without an evaluation)."""
    parts, skipped = make_evaluation_parts(config, env, sac, shard_data)
    return rollout_evaluation(config, env, parts, shard_data), skipped


def rollout_evaluation(config: Config, env: envs.RecoveryEnv, parts: EvaluationParts,
                       shard_data: Callable = lambda tree: tree) -> Callable:
    """`evaluate(sac_state, key) -> metrics` of `parts` as one rollout."""
    def evaluate(sac_state: SACState, key) -> dict:
        """Deterministic-policy episodes from fresh resets (`envs.rollout`, as
        `evaluate.make_rollout` runs them); recovery figures included."""
        _, acc, _ = envs.rollout(env, parts.actor(sac_state), key, config.num_eval_envs,
                                 config.episode_length, parts.fold, parts.init, shard_data)
        return parts.summary(acc)

    return evaluate


def make_collector(config: Config, env: envs.RecoveryEnv, sac: SAC,
                   shard_data: Callable = lambda tree: tree) -> Callable:
    """The chunk's data collection: `collect(sac_state, env_state, episodes, start, key,
    random_actions, held) -> (env_state, episodes, transitions, finished sums, held)`, every
    env stepped `unroll_length` times; a finished env restarts from its `start` state."""
    n_envs, repeat = config.num_envs, config.prefill_action_repeat
    v_step = jax.vmap(env.step)

    def env_step(env_state: State, episodes: EpisodeStats, start: State, action, extra=None):
        """Steps all envs, records transitions with the true next obs, resets finished envs to
        their start state and returns the finished episodes' sums. `extra`: (states, actions)
        of more envs of the same env stepped in the same physics call (an evaluation riding
        along), returned stepped as the last output (None without)."""
        if extra is None:
            nstate, nextra = v_step(env_state, action), None
        else:
            both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), (env_state, action), extra)
            stepped = v_step(*both)
            nstate = jax.tree.map(lambda x: x[:n_envs], stepped)
            nextra = shard_data(jax.tree.map(lambda x: x[n_envs:], stepped))
        tr = envs.transition(env_state, action, nstate)
        ep = EpisodeStats(episodes.ret + nstate.reward,
                          episodes.true_ret + nstate.metrics["true_reward"], episodes.length + 1)
        done = nstate.done > 0
        finished = finished_sums(ep, done, nstate.info["returned"])
        nstate = shard_data(envs.reset_where_done(done, start, nstate))
        ep = jax.tree.map(lambda x: jnp.where(done, 0.0, x), ep)
        return nstate, ep, tr, finished, nextra

    def collect(sac_state, env_state, episodes, start, key, random_actions, held=None,
                ride=None):
        """`unroll_length` steps of every env, by the policy or, where the bool scalar
        `random_actions` (the chunk's `prefill` flag) is set, uniform random actions (each held
        for `prefill_action_repeat` steps of its episode; `held` carries the actions being
        held from one call to the next). Both kinds of action are computed and one selected,
        so one compiled program serves both. Returns the last actions too.
        `ride`: ((act, fold), carry) of an evaluation stepped with the envs, `act(obs, t)`
        and `fold(carry, action, next states, t) -> carry` on carry (states, sums, step t);
        its carry comes back after the actions (None without)."""
        def one(carry, k):
            env_state, episodes, held, ride_carry = carry
            rand = jax.random.uniform(k, (n_envs, env.action_size), minval=-1, maxval=1)
            if repeat > 1:
                fresh = (env_state.info["steps"] % repeat) == 0
                rand = jnp.where(fresh[:, None], rand, held)
            action = sac.policy(sac_state.policy_params, sac_state.normalizer, env_state.obs, k)
            action = jnp.where(random_actions, rand, action)
            extra = None
            if ride is not None:
                ev_state, _, t = ride_carry
                extra = (ev_state, ride[0][0](ev_state.obs, t))
            env_state, episodes, tr, fin, nextra = env_step(env_state, episodes, start, action,
                                                            extra)
            if ride is not None:
                ride_carry = ride[0][1](ride_carry, extra[1], nextra, ride_carry[2])
            return (env_state, episodes, action, ride_carry), (tr, fin)

        keys = jax.random.split(key, config.unroll_length)
        held = jnp.zeros((n_envs, env.action_size)) if held is None else held
        (env_state, episodes, held, ride_carry), (trs, fins) = jax.lax.scan(
            one, (env_state, episodes, held, None if ride is None else ride[1]), keys)
        out = (env_state, episodes, trs, jax.tree.map(jnp.sum, fins), held)
        return out if ride is None else out + (ride_carry,)

    return collect


def make_updates(config: Config, sac: SAC, retrainer: retrain.Retrainer | None,
                 plugin: methods.Plugin = methods.PLAIN) -> tuple:
    """The iteration's gradient steps: (`step((sac_state, rstate), (batch, key),
    train_encoder) -> ((sac_state, rstate), metrics)`, one step: SAC's, or retraining's with
    `retrainer`, with the method `plugin`'s metrics; `updates(sac_state, rstate, batches,
    key)`, all of an iteration's)."""
    recover = retrainer is not None
    every = config.retrain.encoder_update_every if recover and config.retrain.uses_aux_reward else 1

    def sgd_step(carry, xs, train_encoder=True):
        (sac_state, rstate), (batch, key) = carry, xs
        if recover:
            sac_state, rstate, m = retrainer.update(sac_state, rstate, batch, key, train_encoder)
        else:
            with jax.named_scope("sac_update"):
                sac_state, m = sac.update(sac_state, batch, key)
        return (sac_state, rstate), {**m, **plugin.metrics(batch)}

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

    return sgd_step, updates


def make_store(config: Config, buffer: ReplayBuffer, retrainer: retrain.Retrainer | None,
               plugin: methods.Plugin = methods.PLAIN, shard_data: Callable = lambda tree: tree
               ) -> Callable:
    """The chunk's store: `store(sac_state, rstate, sstate, buf, trs, key, prefill) ->
    (sac_state, rstate, sstate, buf)`; `retrainer` in phase recover, `sstate` the method
    `plugin`'s state."""
    recover = retrainer is not None
    label_returns = recover and config.retrain.uses_aux_reward
    shards, n_envs = config.data_shards, config.num_envs

    def store(sac_state, rstate, sstate, buf, trs, key, prefill=False):
        """Shows a time-major chunk to the method's plug-in, labels it with its returns-to-go
        (where the method needs them), updates the normaliser and inserts the chunk into the
        buffer. `prefill`: the chunk's bool flag."""
        sstate, trs = plugin.store(sstate, sac_state, trs, key, prefill)
        episode_labels = label_returns and config.retrain.return_label == "episode"
        if episode_labels:  # labelled when each episode ends, after the insert
            chunk, rows = trs, buffer.insert_rows(buf, config.unroll_length, n_envs)
            trs = trs.replace(return_to_go=jnp.full_like(trs.return_to_go, jnp.nan))
        elif label_returns:
            trs = retrainer.label_returns(sac_state, rstate, trs)
            rstate = retrainer.observe_returns(rstate, trs)
        rows_of = shard_data(replay.shard_rows(trs, shards))
        if config.sac.normalize_observations and not (recover and config.retrain.freeze_normalizer):
            sac_state = sac_state.replace(normalizer=sac_state.normalizer.update(rows_of.obs))
        buf = buffer.add(buf, rows_of)
        if episode_labels:
            rstate, buf = retrainer.label_episodes(sac_state, rstate, buf, chunk, rows)
        return sac_state, rstate, sstate, buf

    return store


def make_trainer(config: Config, initial_networks: dict | None = None,
                 mesh: Mesh | None = None) -> Trainer:
    """Builds the pure per-seed functions of a run of `config`.

    `mesh` (`parallel.make_mesh`) splits the env batch, the buffer and the batches over its
    "data" axis (sharding constraints in the functions; see `compiled_seed_functions`); None
    is one device.

    `initial_networks` (a tree as `checkpoint.load_pretrained` returns: policy, critics,
    log-alpha, normaliser) replaces the fresh networks of every seed: a warm start. Optimiser
    states start fresh and the buffer is prefilled with random actions as in a new run. In
    retraining only pi_pre's actor and normaliser are loaded, its critics too with
    `retrain.load_critic` and its log-alpha unless `retrain.reset_temperature`. Method "sero"
    needs `initial_networks["sero_variance_max"]` (the training phase's m_j).
    `initial_networks["anchor_set"]` (optional, a `retrain.AnchorSet` saved beside pi_pre)
    replaces the anchor rollout at init."""
    env = config.make_env()
    obs_size = env.observation_size
    recover = config.phase == "recover"
    if recover and initial_networks is None:
        raise ValueError("phase 'recover' retrains the pretrained policy pi_pre: pass its "
                         "networks as initial_networks (see checkpoint.load_pretrained)")
    r = config.retrain
    use_sero = methods.get(r.method).sero
    initial_networks = dict(initial_networks or {}) or None
    variance_max = initial_networks.pop("sero_variance_max", None) if initial_networks else None
    anchor_set = initial_networks.pop("anchor_set", None) if initial_networks else None
    # pi_pre as loaded: the retrainer's labels and anchor rollout use its critic, loaded or not.
    pretrained = initial_networks
    if recover:
        keep = (["policy_params", "normalizer"]
                + (["q_params", "target_q_params"] if r.load_critic else [])
                + ([] if r.reset_temperature else ["log_alpha"]))
        initial_networks = {k: initial_networks[k] for k in keep}
    sac = make_sac(obs_size, env.action_size, config.sac, r.sero.dropout if use_sero else 0.0)
    # The one place the trainer asks which method runs: SeRO's plug-in, or none.
    plugin = (sero_lib.make_plugin(r.sero, sac, recover, variance_max) if use_sero
              else methods.PLAIN)
    retrainer = (retrain.make_retrainer(config, config.make_env("train"), sac, anchor_set,
                                        plugin.actor_term) if recover else None)
    sgd_step, updates = make_updates(config, sac, retrainer, plugin)
    buffer = ReplayBuffer(config.buffer_size, config.data_shards)
    shard_data = lambda tree, axis=0: parallel.constrain(mesh, tree, axis)  # noqa: E731
    n_envs = config.num_envs
    v_reset = jax.vmap(env.reset)
    evaluation, no_evaluation = make_evaluation_parts(config, env, sac, shard_data)
    evaluate = rollout_evaluation(config, env, evaluation, shard_data)
    v_step = jax.vmap(env.step)
    collect = make_collector(config, env, sac, shard_data)
    store = make_store(config, buffer, retrainer, plugin, shard_data)

    def example_transition():
        z = jnp.zeros(())
        return Transition(jnp.zeros(obs_size), jnp.zeros(env.action_size), z,
                          jnp.zeros(obs_size), z, z, z, z, z, z)

    def start(key) -> RunState:
        """A fresh run before its prefill: networks (pi_pre's in retraining), the retraining
        and SeRO states, an empty buffer. The envs are zeros of their state's shape, no physics
        (so this program compiles in seconds): the prefill (`train_chunk(rs, prefill=True)`,
        or `init`, which is both) starts them from reset states."""
        k_sac, k_ret, key = jax.random.split(key, 3)
        sac_state = sac.init(k_sac)
        if initial_networks is not None:
            # The loaded policy is also pi_pre, the frozen reference of the KL term (Eq. 3).
            sac_state = sac_state.replace(
                **initial_networks,
                reference_policy_params=initial_networks["policy_params"],
                reference_normalizer=initial_networks["normalizer"])
        rstate = retrainer.init(sac_state.replace(**pretrained), k_ret) if recover else None
        sstate = plugin.init()
        env_shape = jax.eval_shape(lambda k: v_reset(jax.random.split(k, n_envs)), key)
        env_state = shard_data(jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), env_shape))
        buf = buffer.init(example_transition())
        buf = buf.replace(data=shard_data(buf.data))
        return RunState(sac_state, buf, env_state, EpisodeStats.zeros(n_envs),
                        jnp.zeros((), jnp.int32), key, rstate, sstate)

    def init(key) -> RunState:
        """Fresh networks and envs, and a buffer prefilled with random-action transitions:
        `start` then the prefill (`prefill_iterations` iterations of random actions, no
        updates), the same computation the CLI runs as `train_chunk(start(key), True)`."""
        if config.retrain.methods:
            raise ValueError("retrain.methods gives the seeds of a batched run their methods, "
                             "which one seed's init cannot know: use compiled_seed_functions "
                             "(its start sets them), or retrain.method")
        return chunk_loop(start(key), True)[0]

    def sample(buf, key):
        g, b = config.grad_updates_per_iteration, config.batch_size
        return shard_data(buffer.sample(buf, key, b, num_batches=g), axis=1)

    n_pre, ipc = config.prefill_iterations, config.iterations_per_chunk

    def iteration(carry, prefill, no_updates, ride_fns=None):
        """One iteration; where the bool scalar `prefill` is set its actions are random and it
        takes no gradient step (the replay prefill), reporting `no_updates` (zeros of the
        update's metrics) instead. `carry`: (RunState, restart
        states, held prefill actions, sums of the update's and the finished episodes' metrics,
        the riding evaluation's carry or None); `ride_fns`: that evaluation's (act, fold)."""
        rs, start, held, sums, ride_carry = carry
        key, k_col, k_sample, k_upd, k_store = jax.random.split(rs.key, 5)
        # The scopes name the stages in a profile's kernels (experiments/benchmarks/trace_chunk.py).
        with jax.named_scope("collect"):
            env_state, episodes, trs, fin, held, *ride_out = collect(
                rs.sac, rs.env_state, episodes=rs.episodes, start=start, key=k_col,
                random_actions=prefill, held=held,
                ride=None if ride_fns is None else (ride_fns, ride_carry))
            ride_carry = ride_out[0] if ride_out else None
        with jax.named_scope("store"):
            sac_state, rstate, sstate, buf = store(rs.sac, rs.retrain, rs.sero, rs.buffer, trs,
                                                   k_store, prefill=prefill)

        def learn():
            with jax.named_scope("sample"):
                batches = sample(buf, k_sample)
            with jax.named_scope("updates"):
                return updates(sac_state, rstate, batches, k_upd)

        (sac_state, rstate), step_metrics = jax.lax.cond(
            prefill, lambda: ((sac_state, rstate), no_updates), learn)
        rs = RunState(sac_state, buf, env_state, episodes,
                      rs.env_steps + config.steps_per_iteration, key, rstate, sstate)
        sums = jax.tree.map(lambda a, b: a + b.astype(a.dtype), sums, (step_metrics, fin))
        return rs, start, held, sums, ride_carry

    def riding_evaluation(sac_state: SACState, key):
        """An evaluation of `sac_state` with `key` stepped beside the training envs, the
        episodes of `evaluate(sac_state, key)`: ((act, fold) for `collect`'s `ride`, its first
        carry (env states, sums, step 0), `finish(carry) -> metrics`, which steps the rest)."""
        act, keys = evaluation.actor(sac_state), evaluation.action_keys(key)
        length = config.episode_length

        def ride_act(obs, t):
            return act(obs, keys[jnp.minimum(t, length - 1)])

        def ride_fold(carry, action, nstate, t):
            acc = carry[1]
            acc = jax.tree.map(lambda new, old: jnp.where(t < length, new, old),
                               evaluation.fold(acc, action, nstate)[0], acc)
            return nstate, acc, t + 1

        def finish(carry, prefill):
            """The steps the chunk's iterations left, the evaluation's envs stepped alone (none
            in a prefill, whose evaluation nobody reads)."""
            def one(t, c):
                action = ride_act(c[0].obs, t)
                return ride_fold(c, action, shard_data(v_step(c[0], action)), t)
            first = jnp.where(prefill, length, jnp.minimum(carry[2], length))
            carry = jax.lax.fori_loop(first, length, one, carry)
            return evaluation.summary(carry[1])

        return (ride_act, ride_fold), (*evaluation.reset(key), jnp.zeros((), jnp.int32)), finish

    def chunk_loop(rs: RunState, prefill=False, ride=False):
        """The chunk's iterations: `iterations_per_chunk` training ones, or with `prefill` the
        run's `prefill_iterations` random-action ones, from reset envs. `prefill` is a bool
        scalar, traced in the CLI's programs: one program (one compile of the physics step and
        the update) runs both, and its loop's trip count is read on the device. Returns the
        new state, the iterations' (SAC metrics, finished-episode) sums and the evaluation key.
        With `ride` (a Python bool) the evaluation of the incoming policy with that key is
        stepped beside the envs (`train_chunk_riding`): its metrics come fourth."""
        prefill = jnp.asarray(prefill, bool)
        key, k_start, k_eval = jax.random.split(rs.key, 3)
        ride_fns = ride_carry = finish = None
        if ride:
            ride_fns, ride_carry, finish = riding_evaluation(rs.sac, k_eval)
        # Finished envs restart from these states; drawn anew each chunk for diversity.
        start = shard_data(v_reset(jax.random.split(k_start, n_envs)))
        env_state = jax.tree.map(lambda a, b: jnp.where(prefill, a, b), start, rs.env_state)
        rs = rs.replace(key=key, env_state=env_state)
        zeros = lambda tree: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), tree)  # noqa: E731
        # The update's metrics, by shape alone (no physics traced): zeros in a prefill.
        no_updates = zeros(jax.eval_shape(
            lambda: updates(rs.sac, rs.retrain, sample(rs.buffer, key), key)[1]))
        # Zeros of the finished episodes' sums, of their dtypes: no env has finished.
        finished = finished_sums(EpisodeStats.zeros(n_envs), jnp.zeros(n_envs, bool),
                                 rs.env_state.info["returned"])
        carry = (rs, start, jnp.zeros((n_envs, env.action_size)), (no_updates, finished),
                 ride_carry)
        rs, _, _, sums, ride_carry = jax.lax.fori_loop(
            0, jnp.where(prefill, n_pre, ipc),
            lambda i, c: iteration(c, prefill, no_updates, ride_fns), carry)
        # As the run's first chunk sees them: episode sums from the end of the prefill on.
        rs = rs.replace(episodes=jax.tree.map(lambda a, b: jnp.where(prefill, a, b),
                                              EpisodeStats.zeros(n_envs), rs.episodes))
        if ride:
            return rs, sums, k_eval, finish(ride_carry, prefill)
        return rs, sums, k_eval

    def train_chunk(rs: RunState, prefill=False) -> tuple[RunState, dict, jax.Array]:
        """`run_chunk` without its evaluation: `iterations_per_chunk` iterations; returns the
        new state, the training metrics and the key the chunk's evaluation draws from. With
        `prefill` (a bool scalar: see `chunk_loop`) it is the run's prefill instead, from
        `start`'s state, and its metrics mean nothing."""
        TRACE_COUNTS["run_chunk"] += 1
        rs, sums, k_eval = chunk_loop(rs, prefill)
        return rs, training_metrics(rs, sums), k_eval

    def train_chunk_riding(rs: RunState, prefill=False) -> tuple[RunState, dict, dict]:
        """`train_chunk` with the evaluation of the incoming policy (`rs.sac`) stepped in the
        same physics calls as the training envs, finished alone where the chunk has fewer env
        steps than an episode: (new state, training metrics, that evaluation's metrics: the
        episodes of `evaluate_chunk(rs.sac, riding_key(rs))`, though the larger physics batch
        may round differently and contacts grow it)."""
        TRACE_COUNTS["run_chunk"] += 1
        rs, sums, _, ev = chunk_loop(rs, prefill, ride=True)
        ev["nonfinite/eval_return"] = 1.0 - _all_finite(ev["eval/return"])
        return rs, training_metrics(rs, sums), ev

    def training_metrics(rs: RunState, sums) -> dict:
        """A chunk's training metrics from its iterations' sums."""
        sac_m, fin = sums
        n_ep = jnp.maximum(fin["episodes"], 1)
        # SAC's metrics get a sac/ prefix; the retraining step's are already namespaced.
        metrics = {(k if "/" in k else f"sac/{k}"): v / ipc for k, v in sac_m.items()}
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
        return metrics

    def evaluate_chunk(sac_state: SACState, key) -> dict:
        """The chunk's evaluation (`evaluate`) and its non-finite flag."""
        TRACE_COUNTS["evaluate"] += 1
        metrics = evaluate(sac_state, key)
        metrics["nonfinite/eval_return"] = 1.0 - _all_finite(metrics["eval/return"])
        return metrics

    def run_chunk(rs: RunState, prefill=False) -> tuple[RunState, dict]:
        """`iterations_per_chunk` iterations then one evaluation; returns flat scalar metrics.
        The same as `train_chunk` then `evaluate_chunk`, which the CLI compiles as two programs
        (`compiled_chunk_parts`) so that the evaluation's compile need not delay training.
        With `prefill` the run's prefill (see `train_chunk`), and no evaluation: its metrics
        are zeros."""
        rs, metrics, k_eval = train_chunk(rs, prefill)
        skip = no_evaluation()
        skip["nonfinite/eval_return"] = jnp.zeros(())
        metrics.update(jax.lax.cond(jnp.asarray(prefill, bool), lambda: skip,
                                    lambda: evaluate_chunk(rs.sac, k_eval)))
        return rs, metrics

    def update(sac_state, rstate, batch, key):
        (sac_state, rstate), m = sgd_step((sac_state, rstate), (batch, key))
        return sac_state, rstate, m

    stages = Stages(
        lambda sac_state, env_state, episodes, start, key: collect(
            sac_state, env_state, episodes, start, key, random_actions=False)[:4],
        store, sample, update, updates)
    return Trainer(config, env, sac, buffer, init, run_chunk, evaluate, retrainer, mesh, stages,
                   train_chunk, evaluate_chunk, start, train_chunk_riding)


def riding_key(rs: RunState) -> jax.Array:
    """The key `Trainer.train_chunk_riding(rs)` evaluates `rs.sac` with (one seed)."""
    return jax.random.split(rs.key, 3)[2]


def make_train(config: Config, initial_networks: dict | None = None
               ) -> Callable[[jax.Array], tuple[RunState, dict]]:
    """A pure `train(key) -> (final RunState, metrics stacked over chunks)` for one seed."""
    if config.retrain.methods:
        raise ValueError("retrain.methods gives the seeds of a batched run their methods "
                         "(compiled_seed_functions); make_train runs one seed: set "
                         "retrain.method instead")
    trainer = make_trainer(config, initial_networks)

    def train(key):
        # The prefill, then the chunks: one loop over the chunk program, as the CLI runs it
        # (its physics step and update traced once); the prefill's metrics are dropped.
        prefill = jnp.arange(config.num_chunks + 1) == 0
        rs, metrics = jax.lax.scan(trainer.run_chunk, trainer.start(key), prefill)
        return rs, jax.tree.map(lambda x: x[1:], metrics)

    return train


def memory_estimate(config: Config) -> dict[str, int]:
    """Bytes the run's largest arrays take on the device, from shapes alone (nothing is
    allocated): the replay buffers and the env states (running, restart and evaluation
    batches), over all seeds. Networks, batches and XLA's scratch space come on top."""
    env = config.make_env()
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
    takes global arrays only). With retrain.methods every method's block of seeds gets the
    same keys: seed i of each block is seed i of a run of that method alone."""
    methods = max(len(config.retrain.methods), 1)
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds // methods),
                    (methods, 1))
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
    from one trace of `start`."""
    mesh = trainer.mesh
    if mesh is None:
        return None, None
    shape = jax.eval_shape(jax.vmap(trainer.start, spmd_axis_name="seeds"),
                           jax.ShapeDtypeStruct((trainer.config.num_seeds, 2), jnp.uint32))
    return parallel.seeds_sharding(mesh), parallel.run_state_shardings(mesh, shape)


def with_seed_methods(config: Config, run_state: RunState) -> RunState:
    """A seeds-batched RunState with each seed's (Eq. 2 on, Eq. 3's beta) of retrain.methods
    set (`RetrainState.switches`), at start and on resume; unchanged without retrain.methods."""
    r, n = config.retrain, config.num_seeds
    if not r.methods:
        return run_state
    switches = jnp.asarray([(float(methods.get(m).aux_reward), beta) for m, beta in
                            zip(r.seed_methods(n), r.seed_betas(n))], jnp.float32)
    return run_state.replace(retrain=run_state.retrain.replace(switches=switches))


def _jit_over_seeds(trainer: Trainer, fn, in_shardings, out_shardings, donate=(), in_axes=0,
                    then=None):
    """fn vmapped over seeds (`in_axes`), followed by `then` on the batched result, and
    jitted; on the trainer's mesh with those shardings, the seeds' axis named "seeds" for the
    functions' sharding constraints."""
    vmapped = (jax.vmap(fn, in_axes=in_axes) if trainer.mesh is None
               else jax.vmap(fn, in_axes=in_axes, spmd_axis_name="seeds"))

    def mapped(*args):
        out = vmapped(*args)
        return out if then is None else then(out)

    if trainer.mesh is None:
        return jax.jit(mapped, donate_argnums=donate)
    return jax.jit(mapped, in_shardings=in_shardings, out_shardings=out_shardings,
                   donate_argnums=donate)


def prefill_flag(trainer: Trainer, prefill: bool) -> jax.Array:
    """The `prefill` argument of the programs of `compiled_seed_functions` and
    `compiled_chunk_parts`: True for the run's prefill (once, on `start`'s state), False for
    every chunk after it. One flag for all seeds; replicated over the trainer's mesh."""
    x, sharding = np.asarray(prefill, bool), _flag_sharding(trainer)
    return jnp.asarray(x) if sharding is None else parallel.global_array(x, sharding)


def _flag_sharding(trainer: Trainer) -> NamedSharding | None:
    """`prefill_flag`'s layout: replicated over the trainer's mesh; None without one."""
    return None if trainer.mesh is None else NamedSharding(trainer.mesh, PartitionSpec())


def abstract_flag() -> jax.ShapeDtypeStruct:
    """`prefill_flag`'s shape, to lower the chunk programs with."""
    return jax.ShapeDtypeStruct((), jnp.bool_)


def compiled_seed_functions(trainer: Trainer, layout=None):
    """`start` and `run_chunk` vmapped over seeds and jitted; the run state is donated.

    A run is `rs = start(keys)`, then `rs, _ = chunk(rs, prefill_flag(trainer, True))` (the
    prefill: random actions into the buffer, no updates, no evaluation), then
    `rs, metrics = chunk(rs, prefill_flag(trainer, False))` per chunk. The prefill runs in
    the chunk's own program so that the physics step and the update compile once, and the
    first program (`start`) compiles in seconds beside it. With the trainer's mesh the run
    state is laid out by `parallel.run_state_shardings` (seeds over "seeds"; envs and buffer
    rows over "data") and stays so from chunk to chunk. `layout`: `seed_layout(trainer)`, if
    already at hand."""
    keys, state = layout or seed_layout(trainer)
    return (_jit_over_seeds(trainer, trainer.start, keys, state,
                            then=functools.partial(with_seed_methods, trainer.config)),
            _jit_over_seeds(trainer, trainer.run_chunk, (state, _flag_sharding(trainer)),
                            (state, keys), donate=0, in_axes=(0, None)))


def compiled_chunk_parts(trainer: Trainer, layout=None):
    """`Trainer.train_chunk` and `Trainer.evaluate_chunk` vmapped over seeds and jitted, laid out
    as `compiled_seed_functions` lays out the chunk (the run state donated to the first, which
    takes `prefill_flag` beside it and runs the prefill too). The two together compute what its
    chunk does, in two programs: the evaluation's (a second MJX rollout, about a third of the
    chunk's compile) can compile while training runs."""
    keys, state = layout or seed_layout(trainer)
    return (_jit_over_seeds(trainer, trainer.train_chunk, (state, _flag_sharding(trainer)),
                            (state, keys, keys), donate=0, in_axes=(0, None)),
            _jit_over_seeds(trainer, trainer.evaluate_chunk,
                            (None if state is None else state.sac, keys), keys))


def compiled_chunk_riding(trainer: Trainer, layout=None):
    """`Trainer.train_chunk_riding` vmapped over seeds and jitted, laid out as
    `compiled_chunk_parts` lays out the training part (run state donated, `prefill_flag`
    beside it), and `riding_key` over seeds: the chunk that evaluates the incoming policy in
    its own physics calls, and the key that evaluation uses (for `evaluate_chunk` of a last
    policy, which no chunk follows)."""
    keys, state = layout or seed_layout(trainer)
    return (_jit_over_seeds(trainer, trainer.train_chunk_riding,
                            (state, _flag_sharding(trainer)), (state, keys, keys), donate=0,
                            in_axes=(0, None)),
            _jit_over_seeds(trainer, riding_key, (state,), keys))
