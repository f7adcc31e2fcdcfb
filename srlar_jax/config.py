"""Run configuration: one frozen dataclass, validated when built, with presets per env.

`preset(env, size, phase, protocol)` gives the defaults for a task at a size: ``"full"`` for a
GPU run, ``"demo"`` for a small run on a CPU that ends in minutes (``"auto"`` picks ``"full"``
when JAX sees a GPU or TPU and ``"demo"`` otherwise), under a protocol: ``"paper"`` (the
default) runs SeRO's scripts' settings on SeRO's models, ``"fast"`` many envs with few updates
per env step on the brax models. The CLI (`python -m srlar_jax.train`) reads the
preset and then lets every field be overridden (tyro; `--help` lists them all).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Literal

import jax

from srlar_jax import envs, methods
from srlar_jax.sac import SACConfig

Size = Literal["full", "demo"]
SIZES = typing.get_args(Size)
Protocol = Literal["paper", "fast"]
PROTOCOLS = typing.get_args(Protocol)
Method = Literal["srlar", "aux_only", "kl_only", "sero", "sac"]
METHODS = typing.get_args(Method)


class ConfigError(ValueError):
    """An invalid configuration value; the message names the field and the allowed range."""

    def __init__(self, field: str, message: str):
        super().__init__(f"config field '{field}': {message}")
        self.field = field


@dataclasses.dataclass(frozen=True)
class SeroConfig:
    """SeRO (papers/sero-baseline-facts.md), method "sero". Its training phase
    (`--phase train --retrain.method sero`) trains the dropout actor and records the variance
    map; its retraining adds c_aux * -u(s') in OOD states and the consolidation term. The
    coefficients default to Ant's; `preset` sets each task's from the facts page."""

    aux_coef: float = 1.0
    """c_aux: weight of the uncertainty reward -u(s') in OOD states."""
    consol_coef: float = 0.1
    """c_consol: weight of the uncertainty-aware policy consolidation."""
    dropout: float = 0.1
    """Dropout after each hidden layer of the actor, when acting and updating."""
    num_passes: int = 30
    """Stochastic passes of the actor trunk behind u(s)."""


# c_aux, c_consol per task, from the official scripts (c_env = 1 everywhere).
SERO_COEFS = {"halfcheetah": (3.0, 0.5), "hopper": (0.5, 0.5), "walker2d": (1.0, 0.3),
              "ant": (1.0, 0.1), "probe": (1.0, 0.1)}


@dataclasses.dataclass(frozen=True)
class RetrainConfig:
    """The retraining phase (phase "recover"): SRL-AR and its ablations, on one code path.

    | method   | aux reward (Eq. 2) | KL to pi_pre (Eq. 3) | encoder (Eq. 1) |
    | srlar    | yes                | yes                  | yes             |
    | aux_only | yes                | no                   | yes             |
    | kl_only  | no                 | yes                  | no              |
    | sero     | -u(s') (SeroConfig) | consolidation       | no              |
    | sac      | no (OOD reward 0)  | no                   | no              |
    """

    method: Method = "srlar"
    """srlar, aux_only, kl_only or sac (the baseline: OOD reward 0, no aux reward, no KL)."""
    methods: tuple[str, ...] = ()
    """Several of srlar, aux_only, kl_only and sac in one program, one block of num_seeds /
    len(methods) seeds each (seed i runs methods[i // block], with the keys of seed i % block):
    srlar's program, each seed's aux reward and KL switched on or off by its method. Empty:
    every seed runs `method`."""
    kl_betas: tuple[float, ...] = ()
    """With methods: Eq. 3's beta of each block, in the order of methods (0 for aux_only and
    sac), so that one program sweeps it; a method may then come more than once, at different
    betas. Empty: kl_beta for every block with the KL."""
    pretrained: str = "shipped"
    """pi_pre: "shipped" (the policy shipped for --env) or a run's pretrained/ directory."""
    kl_beta: float = 0.1
    """beta of Eq. 3 (srlar, kl_only; with methods, every block's unless kl_betas is given)."""
    kl_where: Literal["in_distribution", "everywhere", "anchor_set"] = "in_distribution"
    """States whose KL to pi_pre enters the actor loss: the batch's in-distribution states (by
    their own OOD flag), all of the batch's, or a fresh draw of pi_pre's anchor-set states each
    update (not in the paper). The paper does not say; see docs/design-notes.md."""
    kl_start_update: int = 0
    """Gradient update of retraining (>= 0) from which the KL of Eq. 3 is on; before it the actor
    loss is SAC's alone (the KL is still logged). 0: the paper's method. See
    docs/design-notes.md."""
    kl_log_std_floor: float = -5.0
    """Eq. 3's KL is computed with both log-stds floored here (a flipped state can make pi_pre
    near-deterministic: docs/design-notes.md)."""
    load_critic: bool = False
    """Load pi_pre's critic (and target critic) too; False starts the critic fresh, as SeRO's
    retraining does (the paper protocol). The actor is always pi_pre's."""
    reset_temperature: bool = True
    """Start at alpha = sac.init_alpha (SeRO's retraining: alpha 1) instead of pi_pre's learnt
    temperature."""
    freeze_normalizer: bool = True
    """Keep pi_pre's observation normaliser fixed while retraining (every method); False updates it
    as in the training phase. See docs/design-notes.md."""
    return_label: Literal["episode", "chunk"] = "episode"
    """Z of Eq. 1's bins: "episode", the discounted return of the rest of the episode, written
    into the buffer when the episode ends (bootstrapped with the label critic only at the time
    limit; rows of running episodes take no part in Eq. 1 and 2 until then); "chunk", the
    return within the collection chunk, bootstrapped where it ends (one step per chunk at
    unroll_length 1)."""
    label_critic: Literal["pretrained", "current"] = "pretrained"
    """Which critic bootstraps the return labels Z of Eq. 1's bins: pi_pre's target critic, frozen
    (with pi_pre's action), or the one being retrained. See docs/design-notes.md."""
    label_ood_value: Literal["zero", "critic"] = "zero"
    """V(s') of the labels' bootstraps where s' is out of distribution: 0, as pi_pre's training
    phase ends the episode there, or the label critic's value. See docs/design-notes.md."""
    return_range: Literal["running", "anchor_set"] = "running"
    """[R_min, R_max] that the K bins split: the running extremes of the anchor set and every replay
    label (Algorithm 1), or the anchor set's label range, fixed (not in the paper). See
    docs/design-notes.md."""
    num_bins: int = 10
    """K: equal-width return bins over [R_min, R_max] (`return_range`)."""
    num_positive_bins: int = 2
    """|B+|: the top bins; the rest are B-."""
    anchors_per_bin: int = 8
    """N: anchors drawn per bin of B+ and from B- for each update."""
    aux_alpha: float = 1.0
    """alpha of Eq. 2."""
    max_aux_reward: float = 10.0
    """r_aux is clipped to [0, max_aux_reward]."""
    aux_reward_where: Literal["ood", "everywhere"] = "ood"
    """Add r_aux in OOD states only (default, as the paper's ablation note and SeRO) or always."""
    lambda1: float = 0.1
    """Eq. 1: weight of the pull term within B+."""
    lambda2: float = 0.1
    """Eq. 1: weight of the push term between B+ and B-."""
    distance: Literal["euclidean", "cosine"] = "euclidean"
    """dis of Eq. 1 and 2."""
    pairs: Literal["rotation", "shuffle"] = "rotation"
    """Eq. 1's pairs among the replay batch and as many anchor-set rows: row i with row i + b//2
    (`abstraction.pairing`), or a uniform shuffle each encoder step (kept for comparison)."""
    encoder_learning_rate: float = 3e-4
    """Adam learning rate of the encoder phi and the discriminator w."""
    encoder_update_every: int = 1
    """The encoder and discriminator take one Adam step on Eq. 1 every this many SAC updates (>= 1,
    dividing grad_updates_per_iteration); r_aux is computed on every update. See
    docs/design-notes.md."""
    embed_dim: int = 32
    """Size of the L2-normalised embedding phi(s, a)."""
    encoder_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the encoder MLP."""
    discriminator_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the discriminator MLP."""
    anchor_envs: int = 64
    """Envs that roll out pi_pre in the normal env to collect the anchor set."""
    anchor_steps: int = 256
    """Steps of that rollout: the anchor set holds anchor_envs * anchor_steps pairs."""
    sero: SeroConfig = dataclasses.field(default_factory=SeroConfig)
    """The SeRO baseline's settings (method sero only)."""

    @property
    def uses_aux_reward(self) -> bool:
        return methods.get(self.method).aux_reward

    @property
    def uses_kl(self) -> bool:
        return methods.get(self.method).kl

    def _per_seed(self, per_block, num_seeds: int, alone) -> tuple:
        """`per_block` (one value per block of `methods`) spread over the seeds of each block,
        or `alone` for every seed without `methods`."""
        if not self.methods:
            return (alone,) * num_seeds
        block = num_seeds // len(self.methods)
        return tuple(v for v in per_block for _ in range(block))

    def seed_methods(self, num_seeds: int) -> tuple[str, ...]:
        """Each seed's method: `methods` in blocks, or `method` for all."""
        return self._per_seed(self.methods, num_seeds, self.method)

    def block_betas(self) -> tuple[float, ...]:
        """Eq. 3's beta of each block of `methods`: kl_betas, or kl_beta where the method has
        the KL and 0 where it has none."""
        return self.kl_betas or tuple(self.kl_beta if methods.get(m).kl else 0.0
                                      for m in self.methods)

    def seed_betas(self, num_seeds: int) -> tuple[float, ...]:
        """Each seed's Eq. 3 beta: its block's (`block_betas`), or kl_beta for all."""
        return self._per_seed(self.block_betas(), num_seeds, self.kl_beta)

    def seed_labels(self, num_seeds: int) -> tuple[str, ...]:
        """Each seed's block label (`methods.block_labels`; metrics.csv's "method" column), or
        `method` for all."""
        return self._per_seed(methods.block_labels(self.methods, self.block_betas()),
                              num_seeds, self.method)


@dataclasses.dataclass(frozen=True)
class Config:
    """A training run (either phase) of one task, over `num_seeds` seeds in one program."""

    env: str = "ant"
    """Task: ant, halfcheetah, hopper, walker2d (the paper's), probe (a plain-JAX test task) or
    one added with envs.register."""
    model: str = "sero"
    """The task's model: sero (SeRO's files and resets, the paper's setting) or brax (ours:
    Brax's files, Euler, fewer solver iterations; faster); the probe has one, point."""
    phase: envs.Phase = "train"
    """train: the normal task, episodes end on leaving the training distribution.
    recover: spawn out of distribution, reward 0 while OOD."""
    num_envs: int = 2048
    """Environments stepped in parallel (per seed)."""
    num_seeds: int = 1
    """Independent seeds, vmapped in one compiled program."""
    devices: int = 1
    """Devices the run is spread over (data parallel: each device steps num_envs / devices
    envs of every seed, holds that share of the replay buffer and of each batch; networks
    replicated, gradients averaged by the compiled step)."""
    seed_devices: int = 1
    """Of `devices`, how many the seeds are split over (the seeds axis on the device mesh);
    the env batch is split over the other devices / seed_devices."""
    seed: int = 0
    """Base PRNG seed; seed i of the run uses jax.random.split(PRNGKey(seed), num_seeds)[i], or
    with retrain.methods the split into num_seeds / len(methods) keys, one per seed of a block."""
    total_env_steps: int = 20_000_000
    """Environment steps per seed, including the random-action prefill."""
    episode_length: int = envs.EPISODE_LENGTH
    """Time limit (steps); reaching it truncates, it does not terminate."""
    unroll_length: int = 1
    """Env steps per env collected in each iteration."""
    grad_updates_per_iteration: int = 8
    """SAC gradient steps per iteration (one sampled batch each)."""
    batch_size: int = 512
    """Transitions per gradient step."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (transitions per seed)."""
    min_replay_size: int = 8192
    """Transitions collected with uniform random actions before training."""
    prefill_action_repeat: int = 1
    """Those random actions are each held for this many steps of an episode (>= 1; the fast
    protocol's retraining holds them for 5). See docs/design-notes.md."""
    num_evals: int = 20
    """Evaluations (and host visits: progress, metrics, checkpoint) over the run."""
    num_eval_envs: int = 128
    """Episodes per evaluation (deterministic policy)."""
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    """SAC hyperparameters."""
    retrain: RetrainConfig = dataclasses.field(default_factory=RetrainConfig)
    """Retraining (phase recover) settings; unused in phase train."""

    def __post_init__(self):
        validate(self)

    def make_env(self, phase: str | None = None) -> envs.RecoveryEnv:
        """The run's env in `phase` (default: the run's phase) on its model."""
        return envs.make(self.env, phase or self.phase, self.episode_length, self.model)

    # --- derived sizes (no second source of truth) ---
    @property
    def data_shards(self) -> int:
        """Devices each seed's env batch, buffer and batches are split over."""
        return self.devices // self.seed_devices if _is_int(self.devices) and _is_int(
            self.seed_devices) and self.seed_devices > 0 else 1

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def prefill_iterations(self) -> int:
        return math.ceil(self.min_replay_size / self.steps_per_iteration)

    @property
    def num_iterations(self) -> int:
        left = self.total_env_steps - self.prefill_iterations * self.steps_per_iteration
        return max(1, math.ceil(left / self.steps_per_iteration))

    @property
    def iterations_per_chunk(self) -> int:
        return max(1, math.ceil(self.num_iterations / self.num_evals))

    @property
    def num_chunks(self) -> int:
        return math.ceil(self.num_iterations / self.iterations_per_chunk)

    @property
    def env_steps_per_chunk(self) -> int:
        return self.iterations_per_chunk * self.steps_per_iteration


def _require(ok: bool, field: str, message: str):
    if not ok:
        raise ConfigError(field, message)


def _require_choices(obj, names, prefix: str):
    """Each `obj.name` must be one of the values of its field's `Literal[...]` annotation."""
    hints = typing.get_type_hints(type(obj))
    for name in names:
        choices = typing.get_args(hints[name])
        v = getattr(obj, name)
        _require(v in choices, prefix + name,
                 f"must be one of {', '.join(map(str, choices))}, got {v!r}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _require_ints(obj, names, prefix="", minimum=1):
    for name in names:
        v = getattr(obj, name)
        _require(_is_int(v) and v >= minimum, prefix + name,
                 f"must be an integer >= {minimum}, got {v!r}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _require_in(obj, name, lo, hi, prefix="", lo_open=True, hi_open=False):
    v = getattr(obj, name)
    ok = _is_number(v) and math.isfinite(v) and (lo < v if lo_open else lo <= v) and (
        v < hi if hi_open else v <= hi)
    _require(ok, prefix + name, f"must be a number in {'(' if lo_open else '['}{lo}, {hi}"
             f"{')' if hi_open else ']'}, got {v!r}")


def _require_finite(obj, names, prefix="", allow_zero=False):
    for name in names:
        v = getattr(obj, name)
        ok = _is_number(v) and math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
        _require(ok, prefix + name, f"must be finite and {'>=' if allow_zero else '>'} 0, got {v}")


def _require_widths(obj, names, prefix=""):
    for name in names:
        v = getattr(obj, name)
        _require(len(v) >= 1 and all(isinstance(h, int) and h >= 1 for h in v), prefix + name,
                 f"must be one or more positive widths, got {v!r}")


def validate(c: Config) -> None:
    """Raises `ConfigError` naming the first invalid field and its allowed range."""
    _require(c.env in envs.known_envs(), "env",
             f"unknown env {c.env!r}; known envs: {', '.join(envs.known_envs())}")
    _require(c.phase in envs.PHASES, "phase", f"must be one of {', '.join(envs.PHASES)}, got {c.phase!r}")
    _require(c.model in envs.models(c.env), "model",
             f"env {c.env!r} has no model {c.model!r}; its models: {', '.join(envs.models(c.env))}")
    _require_ints(c, ("num_envs", "num_seeds", "total_env_steps", "episode_length",
                      "unroll_length", "grad_updates_per_iteration", "batch_size", "buffer_size",
                      "num_evals", "num_eval_envs"))
    _require_ints(c, ("min_replay_size",), minimum=0)
    _require_ints(c, ("prefill_action_repeat",))
    _require(isinstance(c.seed, int), "seed", f"must be an integer, got {c.seed!r}")
    _require(c.batch_size <= c.buffer_size, "batch_size",
             f"must be <= buffer_size ({c.buffer_size}), got {c.batch_size}")
    _require(c.steps_per_iteration <= c.buffer_size, "buffer_size",
             f"must hold one iteration's transitions (num_envs * unroll_length = "
             f"{c.steps_per_iteration}), got {c.buffer_size}")
    _require(c.min_replay_size <= c.buffer_size, "min_replay_size",
             f"must be <= buffer_size ({c.buffer_size}), got {c.min_replay_size}")
    _require_ints(c, ("devices", "seed_devices"))
    _require(c.devices % c.seed_devices == 0, "seed_devices",
             f"must divide devices ({c.devices}), got {c.seed_devices}")
    _require(c.num_seeds % c.seed_devices == 0, "seed_devices",
             f"must divide num_seeds ({c.num_seeds}), got {c.seed_devices}")
    shards = c.data_shards
    for name in ("num_envs", "num_eval_envs", "batch_size", "buffer_size"):
        v = getattr(c, name)
        _require(v % shards == 0, name,
                 f"must be a multiple of the {shards} devices the env batch is split over "
                 f"(devices / seed_devices = {c.devices} / {c.seed_devices}), got {v}")
    s = c.sac
    _require_finite(s, ("learning_rate", "alpha_learning_rate", "init_alpha"), "sac.")
    _require_in(s, "discount", 0.0, 1.0, "sac.")
    _require_in(s, "tau", 0.0, 1.0, "sac.")
    _require_finite(s, ("reward_scaling",), "sac.")
    for k in ("target_entropy_scale", "log_std_min", "log_std_max"):
        v = getattr(s, k)
        _require(_is_number(v) and math.isfinite(v), f"sac.{k}", f"must be a finite number, got {v!r}")
    _require(s.log_std_min < s.log_std_max, "sac.log_std_min",
             f"must be < log_std_max ({s.log_std_max}), got {s.log_std_min}")
    _require_widths(s, ("policy_hidden", "critic_hidden"), "sac.")
    r = c.retrain
    _require(r.method in METHODS, "retrain.method", f"must be one of {', '.join(METHODS)}, got {r.method!r}")
    if r.methods:
        bad = [m for m in r.methods if m not in methods.SRLAR_PROGRAM]
        _require(not bad, "retrain.methods",
                 f"can hold {', '.join(methods.SRLAR_PROGRAM)} (srlar's program), got {', '.join(map(repr, bad))}")
        if r.kl_betas:
            _require(len(r.kl_betas) == len(r.methods), "retrain.kl_betas",
                     f"gives one beta per method of retrain.methods ({len(r.methods)}), got "
                     f"{len(r.kl_betas)}")
            for m, b in zip(r.methods, r.kl_betas):
                _require(_is_number(b) and math.isfinite(b) and b >= 0, "retrain.kl_betas",
                         f"must be finite numbers >= 0, got {b!r}")
                _require(methods.get(m).kl or b == 0, "retrain.kl_betas",
                         f"gives {m} beta {b:g}, but {m} has no KL of Eq. 3: give it 0")
        labels = methods.block_labels(r.methods, r.block_betas())
        _require(len(set(labels)) == len(labels), "retrain.methods",
                 f"names each method once (or once per beta of retrain.kl_betas, betas that "
                 f"differ in their first 6 digits), got {', '.join(labels)}")
        _require(r.method == methods.DEFAULT, "retrain.methods",
                 f"runs {methods.DEFAULT}'s program: leave retrain.method at {methods.DEFAULT} "
                 f"(got {r.method!r})")
        _require(c.phase == "recover", "retrain.methods", "is for phase recover")
        _require(c.num_seeds % len(r.methods) == 0, "retrain.methods",
                 f"needs num_seeds ({c.num_seeds}) to be a multiple of its {len(r.methods)} methods")
    _require(not r.kl_betas or bool(r.methods), "retrain.kl_betas",
             "gives the blocks of retrain.methods their betas; one method's beta is "
             "retrain.kl_beta")
    _require_ints(r, ("num_bins", "anchors_per_bin", "embed_dim", "anchor_envs", "anchor_steps",
                      "encoder_update_every"), "retrain.")
    _require(c.grad_updates_per_iteration % r.encoder_update_every == 0,
             "retrain.encoder_update_every",
             f"must divide grad_updates_per_iteration ({c.grad_updates_per_iteration}), "
             f"got {r.encoder_update_every}")
    _require(_is_int(r.kl_start_update) and r.kl_start_update >= 0, "retrain.kl_start_update",
             f"must be an integer >= 0, got {r.kl_start_update!r}")
    _require(_is_number(r.kl_log_std_floor) and math.isfinite(r.kl_log_std_floor),
             "retrain.kl_log_std_floor", f"must be a finite number, got {r.kl_log_std_floor!r}")
    _require(_is_int(r.num_positive_bins) and 1 <= r.num_positive_bins < r.num_bins, "retrain.num_positive_bins",
             f"must be in [1, num_bins - 1] = [1, {r.num_bins - 1}], got {r.num_positive_bins}")
    _require_finite(r, ("kl_beta", "aux_alpha", "lambda1", "lambda2"), "retrain.", allow_zero=True)
    _require_finite(r, ("max_aux_reward", "encoder_learning_rate"), "retrain.")
    _require_widths(r, ("encoder_hidden", "discriminator_hidden"), "retrain.")
    _require_finite(r.sero, ("aux_coef", "consol_coef"), "retrain.sero.", allow_zero=True)
    _require_in(r.sero, "dropout", 0.0, 1.0, "retrain.sero.", hi_open=True)
    _require_ints(r.sero, ("num_passes",), "retrain.sero.", minimum=2)
    _require_choices(r, ("kl_where", "return_label", "label_critic", "label_ood_value", "return_range",
                         "aux_reward_where", "distance", "pairs"), "retrain.")


def detect_size() -> Size:
    """"full" on a GPU or TPU, "demo" on a CPU."""
    return "full" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "demo"


# The fast protocol's full-size settings per task (GPU): many envs, several gradient steps per
# iteration on large batches, for MJX's throughput (docs/design-notes.md).
_FULL = {
    "ant": dict(num_envs=1024, total_env_steps=60_000_000, batch_size=4096,
                grad_updates_per_iteration=8, buffer_size=4_000_000, min_replay_size=65_536),
    "halfcheetah": dict(num_envs=2048, total_env_steps=30_000_000, batch_size=4096,
                        grad_updates_per_iteration=8, buffer_size=4_000_000, min_replay_size=65_536),
    "hopper": dict(num_envs=2048, total_env_steps=30_000_000, batch_size=4096,
                   grad_updates_per_iteration=8, buffer_size=4_000_000, min_replay_size=65_536),
    "walker2d": dict(num_envs=2048, total_env_steps=30_000_000, batch_size=4096,
                     grad_updates_per_iteration=8, buffer_size=4_000_000, min_replay_size=65_536),
    "probe": dict(num_envs=256, total_env_steps=1_000_000, batch_size=1024,
                  grad_updates_per_iteration=8, buffer_size=1_000_000, min_replay_size=8192),
}

# The planar walkers' training phase under the fast protocol: one gradient update per 4 env
# steps (128 envs, 32 updates of batch 256 per iteration), where their _FULL rows gave weak
# pi_pres (docs/design-notes.md). Retraining keeps the _FULL rows.
_PLANAR_TRAIN_FULL = dict(num_envs=128, total_env_steps=1_000_000, batch_size=256,
                          grad_updates_per_iteration=32, buffer_size=1_000_000,
                          min_replay_size=10_000, num_evals=10)
_TRAIN_FULL = {"hopper": _PLANAR_TRAIN_FULL, "walker2d": _PLANAR_TRAIN_FULL}

# A demonstration that ends in minutes on a laptop CPU: few envs, tiny networks.
_DEMO = dict(num_envs=16, total_env_steps=16_000, batch_size=256, grad_updates_per_iteration=2,
             buffer_size=20_000, min_replay_size=1024, num_evals=4, num_eval_envs=4,
             episode_length=200, retrain=RetrainConfig(anchor_envs=8, anchor_steps=64))
# Retraining: SeRO's budget is 1M env steps; MJX affords more. The demo on a CPU keeps the
# pretrained networks and few envs.
_RECOVER_FULL = dict(total_env_steps=10_000_000, min_replay_size=1_048_576,
                     prefill_action_repeat=5)
_RECOVER_DEMO = dict(num_envs=8, total_env_steps=6_000, min_replay_size=512, batch_size=128,
                     episode_length=200, num_eval_envs=4, num_evals=3,
                     retrain=RetrainConfig(anchor_envs=8, anchor_steps=64,
                                           encoder_hidden=(64, 64)))
_DEMO_SAC = dict(policy_hidden=(64, 64), critic_hidden=(64, 64))


# The paper's protocol, as SeRO's scripts run it (papers/sero-baseline-facts.md): per seed and
# phase 1M env steps, one gradient update of batch 256 per env step (16 envs stepped together,
# 16 updates an iteration), a 1M buffer, 10k uniform random warm-up steps without action hold,
# alpha lr 3e-5, no observation normaliser; retraining loads pi_pre's actor only, with a fresh
# critic and alpha 1 (RetrainConfig's defaults).
_PAPER = dict(num_envs=16, unroll_length=1, grad_updates_per_iteration=16, batch_size=256,
              buffer_size=1_000_000, min_replay_size=10_000, prefill_action_repeat=1,
              total_env_steps=1_000_000, num_evals=20, num_eval_envs=16)
_PAPER_SAC = dict(alpha_learning_rate=3e-5, normalize_observations=False)
# The paper protocol shortened for a CPU: its update rate and warm-up rule, fewer steps.
_PAPER_DEMO = dict(num_envs=8, unroll_length=1, grad_updates_per_iteration=8, batch_size=256,
                   buffer_size=20_000, min_replay_size=1024, prefill_action_repeat=1,
                   total_env_steps=8_000, num_evals=4, num_eval_envs=4, episode_length=200,
                   retrain=RetrainConfig(anchor_envs=8, anchor_steps=64, encoder_hidden=(64, 64)))


def preset(env: str = "ant", size: Size | Literal["auto"] = "auto", phase: str = "train",
           protocol: str = "paper", method: str = "srlar", **overrides) -> Config:
    """The preset config of `env` at `size` under `protocol` ("paper": SeRO's scripts' rates,
    on SeRO's model where the task has one; "fast": many envs and few updates per env step,
    on the brax model), for `method`, with `overrides` applied (SAC fields under sac=)."""
    if env not in envs.known_envs():
        raise ConfigError("env", f"unknown env {env!r}; known envs: {', '.join(envs.known_envs())}")
    if size == "auto":
        size = detect_size()
    if size not in SIZES:
        raise ConfigError("size", f"must be auto, full or demo, got {size!r}")
    if protocol not in PROTOCOLS:
        raise ConfigError("protocol", f"must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if method not in METHODS:
        raise ConfigError("retrain.method", f"must be one of {', '.join(METHODS)}, got {method!r}")
    if env not in _FULL:
        raise ConfigError("env", f"no preset for registered env {env!r}: build its Config "
                          "directly")
    # Retraining loads pi_pre, so the networks keep the widths of the shipped policies.
    sac_fields = {} if size == "full" or phase == "recover" else dict(_DEMO_SAC)
    retrain_fields = {}
    if protocol == "paper":
        fields = dict(_PAPER if size == "full" else _PAPER_DEMO)
        sac_fields.update(_PAPER_SAC)
        model = envs.default_model(env)
    else:
        fields = dict(_FULL[env]) if size == "full" else dict(_DEMO)
        if phase == "recover":
            fields.update(_RECOVER_FULL if size == "full" else _RECOVER_DEMO)
        elif size == "full":
            fields.update(_TRAIN_FULL.get(env, {}))
        model = "brax" if "brax" in envs.models(env) else envs.default_model(env)
        if not methods.is_sero(method):  # pi_pre's critic and temperature, as SeRO's own retraining does not
            retrain_fields = dict(load_critic=True, reset_temperature=False)
    aux, consol = SERO_COEFS[env]
    retrain = fields.get("retrain", RetrainConfig())
    fields["retrain"] = dataclasses.replace(retrain, method=method, **retrain_fields,
                                            sero=dataclasses.replace(
                                                retrain.sero, aux_coef=aux, consol_coef=consol))
    fields["model"] = model
    sac = overrides.pop("sac", None)
    fields.update(overrides)
    return Config(env=env, phase=phase, sac=sac or SACConfig(**sac_fields), **fields)
