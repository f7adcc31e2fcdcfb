"""What the retraining phase (phase "recover") adds to the SAC step: SRL-AR and its ablations.

- The anchor set: pi_pre rolled out in the normal env, with the return-to-go of every
  state-action pair (the in-distribution, high-return examples of DESIGN.md).
- Return labels: Z^pi(s, a) of every collected transition (`abstraction.returns_to_go`,
  bootstrapped with the target critic) and the running return range.
- The step: Eq. 2's auxiliary reward from the anchor-sampling kernel is added to the batch's
  reward, SAC updates with the KL term of Eq. 3 as its actor term (`kl_term`; or a method's
  own, e.g. SeRO's consolidation), and the encoder and discriminator take one step on Eq. 1.

`make_retrainer(config, train_env, sac, anchor_set, actor_term)` returns the pure functions;
the method switch of `RetrainConfig` decides which parts run, on one code path. The anchor set
is the one saved beside pi_pre by its training phase (`make_anchor_collector`,
`checkpoint.save_anchor_set`) or, when none was saved, collected the same way when retraining
starts.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from srlar_jax import abstraction, aux_reward, envs, networks, replay
from srlar_jax.config import Config
from srlar_jax.replay import Transition
from srlar_jax.sac import SAC, ActorTerm, SACState


def kl_term(sac: SAC, beta, where: str = "in_distribution", start_update: int = 0,
            log_std_floor: float = -5.0, kl_states=None) -> ActorTerm:
    """Eq. 3 as SAC's actor term: beta * KL(pi(.|s) || pi_pre(.|s)), pi_pre the state's frozen
    reference policy, averaged over the batch's states with obs_ood == 0 (`where`
    "in_distribution"), all of them ("everywhere"), or the raw states `kl_states`
    ("anchor_set"; required then, refused otherwise). Both log-stds are floored at
    `log_std_floor`. The term is off (its KL still logged) before update `start_update`.
    `beta` is a float or a traced scalar (a seed's own beta of retrain.methods)."""
    if (where == "anchor_set") != (kl_states is not None):
        raise ValueError("kl_term(where='anchor_set') takes the KL's states as kl_states; "
                         + ("pass them" if kl_states is None else
                            f"where={where!r} uses the batch's states: pass none"))

    def prepare(state: SACState, batch: Transition, key):
        if where == "anchor_set":
            kl_obs = sac.normalize(state.normalizer, kl_states)
            ref_mean, ref_log_std, w = jax.lax.stop_gradient((*sac.actor.apply(
                state.reference_policy_params,
                sac.normalize(state.reference_normalizer, kl_states)),
                jnp.ones(kl_states.shape[0])))
        else:
            # The states the policy acts in: obs_ood (batch.ood is the next state's, which
            # would count the last OOD step of every turn-over and leave out every fall).
            ref_obs = sac.normalize(state.reference_normalizer, batch.obs)
            w = (1.0 - batch.obs_ood if where == "in_distribution"
                 else jnp.ones_like(batch.obs_ood))
            ref_mean, ref_log_std, w = jax.lax.stop_gradient(
                (*sac.actor.apply(state.reference_policy_params, ref_obs), w))
        scale = (state.num_updates >= start_update).astype(jnp.float32)

        def term(policy_params, mean, log_std):
            floor = lambda ls: jnp.maximum(ls, log_std_floor)  # noqa: E731
            if where == "anchor_set":
                mean, log_std = sac.losses.dist(policy_params, kl_obs, None)
            kl_s = networks.gaussian_kl(mean, floor(log_std), ref_mean, floor(ref_log_std))
            kl = jnp.sum(w * kl_s) / jnp.maximum(jnp.sum(w), 1.0)
            return scale * beta * kl, {"kl_to_pretrained": kl}

        return key, term

    return prepare


@struct.dataclass
class AnchorSet:
    obs: jax.Array  # (M, obs_size)
    action: jax.Array  # (M, action_size)
    return_to_go: jax.Array  # (M,)


@struct.dataclass
class PendingEpisodes:
    """Each env's running episode, not yet labelled: its transitions' buffer rows and rewards."""

    rows: jax.Array  # (num_envs, episode_length) int32
    reward: jax.Array  # (num_envs, episode_length)
    length: jax.Array  # (num_envs,) int32: steps taken in the episode so far

    @classmethod
    def empty(cls, num_envs: int, episode_length: int) -> "PendingEpisodes":
        return cls(jnp.zeros((num_envs, episode_length), jnp.int32),
                   jnp.zeros((num_envs, episode_length)), jnp.zeros(num_envs, jnp.int32))


@struct.dataclass
class RetrainState:
    encoder_params: dict  # {"encoder": phi, "discriminator": w}
    encoder_opt_state: optax.OptState
    return_range: abstraction.ReturnRange
    anchor_set: AnchorSet
    label_q_params: dict  # pi_pre's target critic, frozen: V(s') of the return labels
    pending: PendingEpisodes  # retrain.return_label "episode": the episodes being collected
    # retrain.methods: this seed's switches, (Eq. 2's reward on: 0 or 1, Eq. 3's beta), set
    # from the config at start and on resume (`with_seed_methods`); None where every seed
    # runs retrain.method. (Checkpoints before the per-seed beta hold 0 or 1 as the second.)
    switches: jax.Array | None = None


class Retrainer(NamedTuple):
    init: Callable[[SACState, jax.Array], RetrainState]
    label_returns: Callable[[SACState, RetrainState, Transition], Transition]  # time-major chunk
    # (sac_state, rstate, buffer state, time-major chunk, its buffer rows) -> (rstate, buffer
    # state): return_label "episode", the chunk already in the buffer.
    label_episodes: Callable
    observe_returns: Callable[[RetrainState, Transition], RetrainState]
    update: Callable  # (sac_state, retrain_state, batch, key) -> (sac_state, retrain_state, metrics)
    aux_rewards: Callable  # (sac_state, retrain_state, batch, obs, action, key) -> r_aux
    encoder: networks.Encoder
    discriminator: networks.Discriminator


def make_anchor_collector(config: Config, train_env: envs.RecoveryEnv, sac: SAC
                          ) -> Callable[[SACState, jax.Array], AnchorSet]:
    """`collect(sac_state, key)`: pi_pre (stochastic, as it acted in training) in the normal
    env, retrain.anchor_envs x retrain.anchor_steps pairs with their returns-to-go
    (bootstrapped with pi_pre's target critic at the rollout's end)."""
    r = config.retrain
    label_returns = make_return_labeller(config, sac)

    def collect(sac_state, key) -> AnchorSet:
        k_reset, k_roll = jax.random.split(key)
        start = jax.vmap(train_env.reset)(jax.random.split(k_reset, r.anchor_envs))

        def one(state, k):
            a = sac.policy(sac_state.policy_params, sac_state.normalizer, state.obs, k)
            n = jax.vmap(train_env.step)(state, a)
            return envs.reset_where_done(n.done > 0, start, n), envs.transition(state, a, n)

        _, trs = jax.lax.scan(one, start, jax.random.split(k_roll, r.anchor_steps))
        trs = replay.flatten_time(label_returns(sac_state.policy_params, sac_state.normalizer,
                                                sac_state.target_q_params, trs))
        return AnchorSet(trs.obs, trs.action, trs.return_to_go)

    return collect


def make_return_labeller(config: Config, sac: SAC) -> Callable:
    """`label(policy_params, normalizer, target_q_params, trs)` fills `return_to_go` of a
    time-major (T, n_envs) chunk: Z^pi by a reverse scan, cut at terminations, bootstrapped at
    truncations and the chunk's end with V(s') ~ min_i Q_target_i(s', tanh(mean pi(s'))) of
    the given policy, its normaliser and target critic; V(s') = 0 where s' is out of
    distribution if `retrain.label_ood_value` is "zero". The critic learnt returns of
    reward * sac.reward_scaling, so V is divided by that scale: a label is on the scale of the
    env's reward, like the anchor set's returns and the bins over both."""
    gamma = config.sac.discount
    value = make_label_value(config, sac)

    def label(policy_params, normalizer, target_q_params, trs: Transition) -> Transition:
        v = value(policy_params, normalizer, target_q_params, trs)
        z = abstraction.returns_to_go(trs.reward, trs.termination, trs.truncation, v, gamma)
        return trs.replace(return_to_go=z)

    return label


def make_label_value(config: Config, sac: SAC) -> Callable:
    """`value(policy_params, normalizer, target_q_params, trs)`: V(s') of each transition's
    true next state that return labels bootstrap with, min_i Q_target_i(s', tanh(mean pi(s')))
    on the env's reward scale; 0 where s' is out of distribution if `retrain.label_ood_value`
    is "zero"."""
    zero_ood = config.retrain.label_ood_value == "zero"
    scale = config.sac.reward_scaling

    def value(policy_params, normalizer, target_q_params, trs: Transition):
        o = sac.normalize(normalizer, trs.next_obs)
        mean, _ = sac.actor.apply(policy_params, o)
        v = jnp.min(sac.critic.apply(target_q_params, o, jnp.tanh(mean)), axis=-1) / scale
        return jnp.where(trs.ood > 0, 0.0, v) if zero_ood else v

    return value


def make_retrainer(config: Config, train_env: envs.RecoveryEnv, sac: SAC,
                   anchor_set: AnchorSet | None = None,
                   actor_term: ActorTerm | None = None) -> Retrainer:
    """`anchor_set`: the one saved beside pi_pre; None collects one in `init`. `actor_term`:
    a method's own term of the actor loss (SeRO's consolidation), used where Eq. 3 is off."""
    r = config.retrain
    encoder = networks.Encoder(r.embed_dim, tuple(r.encoder_hidden))
    discriminator = networks.Discriminator(tuple(r.discriminator_hidden))
    contrastive_loss = abstraction.make_permuted_contrastive_loss(
        encoder, discriminator, r.lambda1, r.lambda2, r.distance)
    opt = optax.adam(r.encoder_learning_rate)
    K, P, N = r.num_bins, r.num_positive_bins, r.anchors_per_bin
    # With retrain.methods the KL is computed (and logged) for every block, applied at its beta.
    use_kl = r.uses_kl and (r.kl_beta > 0 or any(b > 0 for b in r.block_betas()))

    def normalize(sac_state, obs):
        return sac.normalize(sac_state.normalizer, obs)

    label = make_return_labeller(config, sac)
    value = make_label_value(config, sac)
    collect_anchor_set = make_anchor_collector(config, train_env, sac)

    def label_critic(sac_state: SACState, rstate: RetrainState):
        """(policy, normaliser, target critic) the labels bootstrap with: pi_pre's, frozen, or
        the live ones (`retrain.label_critic`)."""
        if r.label_critic == "pretrained":
            return (sac_state.reference_policy_params, sac_state.reference_normalizer,
                    rstate.label_q_params)
        return sac_state.policy_params, sac_state.normalizer, sac_state.target_q_params

    def label_returns(sac_state: SACState, rstate: RetrainState, trs: Transition) -> Transition:
        """Z of a collected chunk ("chunk" labels), bootstrapped with the label critic."""
        return label(*label_critic(sac_state, rstate), trs)

    def label_episodes(sac_state: SACState, rstate: RetrainState, buf, trs: Transition, rows):
        """"episode" labels: the chunk `trs` (T, num_envs), written unlabelled (NaN) at buffer
        `rows` (T, num_envs), joins each env's running episode; every episode that ends in it
        gets Z of each of its steps (`abstraction.episode_returns`, bootstrapped with the label
        critic where the time limit cut it) written into its rows, and the running range sees
        them. Returns (rstate, buffer state)."""
        v = value(*label_critic(sac_state, rstate), trs)
        capacity = buf.data.return_to_go.shape[0]
        steps = jnp.arange(config.episode_length)

        def one(carry, x):
            pending, z_col, rng = carry
            tr, row, v_next = x
            n = pending.length
            at = steps[None, :] == n[:, None]
            pending = PendingEpisodes(jnp.where(at, row[:, None], pending.rows),
                                      jnp.where(at, tr.reward[:, None], pending.reward), n + 1)
            term, trunc = tr.termination > 0, tr.truncation > 0
            done = term | trunc
            z = abstraction.episode_returns(pending.reward, pending.length,
                                            jnp.where(trunc & ~term, v_next, 0.0), config.sac.discount)
            write = done[:, None] & (steps[None, :] < pending.length[:, None])
            idx = jnp.where(write, pending.rows, capacity).reshape(-1)
            z_col = z_col.at[idx].set(z.reshape(-1), mode="drop")
            if r.return_range == "running":
                rng = rng.update(z, write)
            pending = pending.replace(length=jnp.where(done, 0, pending.length))
            return (pending, z_col, rng), None

        (pending, z_col, rng), _ = jax.lax.scan(
            one, (rstate.pending, buf.data.return_to_go, rstate.return_range), (trs, rows, v))
        buf = buf.replace(data=buf.data.replace(return_to_go=z_col))
        return rstate.replace(pending=pending, return_range=rng), buf

    def init(sac_state: SACState, key) -> RetrainState:
        k_anchor, k_enc, k_disc = jax.random.split(key, 3)
        anchors = anchor_set if anchor_set is not None else collect_anchor_set(sac_state, k_anchor)
        obs, act = anchors.obs[:1], anchors.action[:1]
        params = {"encoder": encoder.init(k_enc, obs, act),
                  "discriminator": discriminator.init(k_disc, jnp.zeros((1, r.embed_dim)),
                                                      jnp.zeros((1, r.embed_dim)))}
        rng = abstraction.ReturnRange.init().update(anchors.return_to_go)
        # sac_state holds all of pi_pre's networks here, its critic included.
        switches = jnp.ones(2) if r.methods else None  # set per seed by `with_seed_methods`
        return RetrainState(params, opt.init(params), rng, anchors, sac_state.target_q_params,
                            PendingEpisodes.empty(config.num_envs, config.episode_length),
                            switches)

    def observe_returns(rstate: RetrainState, trs: Transition) -> RetrainState:
        if r.return_range == "anchor_set":  # fixed at the anchor set's range by init
            return rstate
        return rstate.replace(return_range=rstate.return_range.update(trs.return_to_go))

    def _pool_bins(rstate, batch):
        """(bins, labelled) of the anchor-sampling pool: the anchor set's rows, then the
        batch's; rows of episodes still running (NaN labels) are not labelled (bin 0)."""
        rng, aset = rstate.return_range, rstate.anchor_set
        z = jnp.concatenate([aset.return_to_go, batch.return_to_go])
        labelled = jnp.isfinite(z)
        bins = abstraction.bin_index(jnp.where(labelled, z, 0.0), rng.r_min, rng.r_max, K)
        return jnp.where(labelled, bins, 0), labelled

    def aux_of(sac_state, rstate, params, batch, pool, phi, key):
        """Eq. 2 for the embeddings `phi` (B', D), with anchors drawn from the anchor set and
        `batch` (a replay batch), whose (bins, labelled) are `pool` (`_pool_bins`): (r_aux
        (B',), the anchors)."""
        aset = rstate.anchor_set
        pool_bins, labelled = pool
        pool_obs = jnp.concatenate([aset.obs, batch.obs])
        pool_act = jnp.concatenate([aset.action, batch.action])
        # B+ from the anchor set and the batch, B- from the batch (replay) rows only: the
        # anchor set is pi_pre upright, not the low-return OOD data B- stands for.
        from_replay = jnp.arange(pool_bins.shape[0]) >= aset.obs.shape[0]
        anchors = aux_reward.sample_anchors(key, pool_bins, labelled, K, P, N,
                                            negative_valid=from_replay)
        idx = jnp.concatenate([anchors.positive.reshape(-1), anchors.negative])
        phi_anchor = encoder.apply(params["encoder"], normalize(sac_state, pool_obs[idx]),
                                   pool_act[idx])
        d_plus, d_minus = aux_reward.distance_sums(
            phi, phi_anchor[: P * N].reshape(P, N, -1), anchors.positive_mask,
            phi_anchor[P * N:], anchors.negative_mask, r.distance)
        r_aux = jax.lax.stop_gradient(
            aux_reward.aux_reward(d_plus, d_minus, r.aux_alpha, r.max_aux_reward,
                                  anchors=anchors))
        return r_aux, anchors

    def aux_rewards(sac_state, rstate, batch, obs, action, key):
        """r_aux (Eq. 2) of any state-action pairs (obs raw, as stored) under the current
        encoder, with anchors drawn as `update` draws them for `batch`: e.g. to see how it
        grades the states before a return (experiments/archive/probe_aux_shaping.py)."""
        params = rstate.encoder_params
        phi = encoder.apply(params["encoder"], normalize(sac_state, obs), action)
        return aux_of(sac_state, rstate, params, batch, _pool_bins(rstate, batch), phi, key)[0]

    def update(sac_state: SACState, rstate: RetrainState, batch: Transition, key,
               train_encoder: bool = True):
        """One retraining step: r_aux into the batch (Eq. 2), SAC with its actor term (Eq. 3,
        or SeRO's consolidation), the encoder on Eq. 1. With `train_encoder` False (a Python
        bool: the step of `retrain.encoder_update_every` that is not the first of its group)
        the encoder and the discriminator are left as they are and r_aux comes from a forward
        pass alone; the keys are drawn as with it, so the same batch gets the same anchors and
        r_aux."""
        metrics = {}
        if r.uses_aux_reward:
            k_anchor, k_pair, k_rows, key = jax.random.split(key, 4)
            params, rng, aset = rstate.encoder_params, rstate.return_range, rstate.anchor_set
            b = batch.obs.shape[0]
            pool = _pool_bins(rstate, batch)
            pool_bins, labelled = pool

            # The scope names the step's kernels in a profile (experiments/benchmarks/trace_chunk.py).
            with jax.named_scope("encoder_update" if train_encoder else "encoder_forward"):
                if train_encoder:
                    # Eq. 1 on pairs drawn from the replay batch and as many anchor-set rows:
                    # without the anchors, early retraining batches (all OOD, return ~0) hold no
                    # B+ pair. The rows are encoded once; their first b embeddings, phi(s, a) of
                    # the batch under the encoder before this step, also give r_aux below.
                    rows = jax.random.randint(k_rows, (b,), 0, aset.obs.shape[0])
                    e_obs = normalize(sac_state, jnp.concatenate([batch.obs, aset.obs[rows]]))
                    e_act = jnp.concatenate([batch.action, aset.action[rows]])
                    e_bins = jnp.concatenate([pool_bins[-b:], pool_bins[rows]])
                    e_valid = jnp.concatenate([labelled[-b:], labelled[rows]])
                    e_pos = abstraction.is_positive(e_bins, K, P)
                    # retrain.pairs: row i with row i + b//2 (abstraction.pairing), or a
                    # shuffle; k_pair is drawn either way, so the other keys stay the same.
                    perm = (abstraction.pairing(2 * b) if r.pairs == "rotation"
                            else jax.random.permutation(k_pair, 2 * b))
                    (enc_loss, (enc_m, e_phi)), grads = jax.value_and_grad(
                        contrastive_loss, has_aux=True)(params, e_obs, e_act, perm, e_bins, e_pos,
                                                        e_valid)
                    phi = e_phi[:b]
                    updates, opt_state = opt.update(grads, rstate.encoder_opt_state)
                    rstate = rstate.replace(encoder_params=optax.apply_updates(params, updates),
                                            encoder_opt_state=opt_state)
                    enc_metrics = {"encoder/loss": enc_loss, **enc_m}
                else:
                    enc_metrics = {}
                    phi = encoder.apply(params["encoder"], normalize(sac_state, batch.obs),
                                        batch.action)

            # r_aux from the encoder before this step (`params`).
            with jax.named_scope("aux_reward"):
                r_aux, anchors = aux_of(sac_state, rstate, params, batch, pool, phi=phi,
                                        key=k_anchor)
            applies = (batch.ood > 0) if r.aux_reward_where == "ood" else jnp.ones(b, bool)
            if rstate.switches is not None:  # this seed's method (retrain.methods)
                applies = applies & (rstate.switches[0] > 0)
            batch = batch.replace(reward=batch.reward + applies * r_aux)
            metrics = {
                "retrain/aux_reward": jnp.mean(r_aux),
                "retrain/aux_reward_applied": jnp.mean(applies * r_aux),
                "retrain/positive_fraction": jnp.sum(
                    abstraction.is_positive(pool_bins[-b:], K, P) & labelled[-b:])
                / jnp.maximum(jnp.sum(labelled[-b:]), 1),
                "retrain/labelled_fraction": jnp.mean(labelled[-b:]),
                # Batches whose B+ and B- both held candidates (r_aux is 0 elsewhere).
                "retrain/aux_reward_defined": aux_reward.defined(anchors).astype(jnp.float32),
                # The running range the K bins split, and B+'s lower edge: one extreme
                # label stretches the range and moves rows across that edge.
                "retrain/return_min": rng.r_min, "retrain/return_max": rng.r_max,
                "retrain/positive_edge": abstraction.positive_edge(rng.r_min, rng.r_max, K, P),
                **enc_metrics}
        term = actor_term
        if use_kl:
            kl_states = None
            if r.kl_where == "anchor_set":
                # Eq. 3 over pi_pre's own normal-env states: batch_size rows of the anchor set.
                k_kl, key = jax.random.split(key)
                aset = rstate.anchor_set
                kl_states = aset.obs[jax.random.randint(k_kl, (batch.obs.shape[0],), 0,
                                                        aset.obs.shape[0])]
            beta = r.kl_beta if rstate.switches is None else rstate.switches[1]  # a seed's own
            term = kl_term(sac, beta, r.kl_where, r.kl_start_update, r.kl_log_std_floor,
                           kl_states)
        with jax.named_scope("sac_update"):
            sac_state, sac_metrics = sac.update(sac_state, batch, key, term)
        return sac_state, rstate, {**sac_metrics, **metrics}

    return Retrainer(init, label_returns, label_episodes, observe_returns, update, aux_rewards,
                     encoder, discriminator)
