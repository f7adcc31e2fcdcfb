"""Property-based: every invalid config value gives `ConfigError` naming its field, never
another exception (hypothesis draws the values)."""

import dataclasses

import pytest
from hypothesis import given, settings, strategies as st

from srlar_jax import config as config_lib
from srlar_jax.config import ConfigError, RetrainConfig, SeroConfig
from srlar_jax.sac import SACConfig

BASE = config_lib.preset("hopper", "demo")

not_a_number = st.one_of(st.text(max_size=3), st.none(), st.lists(st.integers(), max_size=2),
                         st.booleans())
non_finite = st.sampled_from([float("nan"), float("inf"), float("-inf")])
not_positive_int = st.one_of(st.integers(max_value=0), st.floats(allow_nan=True), not_a_number)

INT_FIELDS = ["num_envs", "num_seeds", "total_env_steps", "episode_length", "unroll_length",
              "grad_updates_per_iteration", "batch_size", "buffer_size", "num_evals",
              "num_eval_envs"]
SAC_POSITIVE = ["learning_rate", "alpha_learning_rate", "init_alpha", "reward_scaling"]
SAC_UNIT = ["discount", "tau"]
RETRAIN_NON_NEGATIVE = ["kl_beta", "aux_alpha", "lambda1", "lambda2"]
RETRAIN_POSITIVE = ["max_aux_reward", "encoder_learning_rate"]
RETRAIN_INTS = ["num_bins", "num_positive_bins", "anchors_per_bin", "embed_dim", "anchor_envs",
                "anchor_steps"]

SETTINGS = settings(max_examples=60, deadline=None)


def _raises(field, build):
    with pytest.raises(ConfigError, match=f"'{field}'"):
        build()


@SETTINGS
@given(st.sampled_from(INT_FIELDS), not_positive_int)
def test_integer_fields(field, value):
    _raises(field, lambda: dataclasses.replace(BASE, **{field: value}))


@SETTINGS
@given(st.sampled_from(SAC_POSITIVE),
       st.one_of(st.floats(max_value=0.0), non_finite, not_a_number))
def test_sac_positive_fields(field, value):
    _raises(f"sac.{field}", lambda: dataclasses.replace(BASE, sac=SACConfig(**{field: value})))


@SETTINGS
@given(st.sampled_from(SAC_UNIT),
       st.one_of(st.floats(max_value=0.0), st.floats(min_value=1.0, exclude_min=True), non_finite,
                 not_a_number))
def test_sac_unit_interval_fields(field, value):
    _raises(f"sac.{field}", lambda: dataclasses.replace(BASE, sac=SACConfig(**{field: value})))


@SETTINGS
@given(st.sampled_from(RETRAIN_NON_NEGATIVE + RETRAIN_POSITIVE + RETRAIN_INTS),
       st.one_of(st.floats(max_value=-1e-9), non_finite, not_a_number, st.integers(max_value=-1)))
def test_retrain_fields(field, value):
    _raises(f"retrain.{field}",
            lambda: dataclasses.replace(BASE, retrain=RetrainConfig(**{field: value})))


@SETTINGS
@given(st.one_of(st.floats(max_value=0.0), st.floats(min_value=1.0), non_finite, not_a_number))
def test_sero_dropout(value):
    _raises("retrain.sero.dropout", lambda: dataclasses.replace(
        BASE, retrain=RetrainConfig(sero=SeroConfig(dropout=value))))


@SETTINGS
@given(st.one_of(st.text(max_size=8), st.none(), st.integers()))
def test_unknown_env_method_phase(value):
    for field, build in (("env", lambda: dataclasses.replace(BASE, env=value)),
                         ("phase", lambda: dataclasses.replace(BASE, phase=value)),
                         ("retrain.method", lambda: dataclasses.replace(
                             BASE, retrain=RetrainConfig(method=value)))):
        known = {"env": config_lib.envs.TASKS, "phase": ("train", "recover"),
                 "retrain.method": config_lib.METHODS}[field]
        if value in known:
            continue
        _raises(field, build)


@SETTINGS
@given(st.sampled_from(["policy_hidden", "critic_hidden"]),
       st.one_of(st.just(()), st.lists(st.integers(max_value=0), min_size=1, max_size=3).map(tuple),
                 st.lists(st.floats(), min_size=1, max_size=2).map(tuple)))
def test_network_widths(field, value):
    _raises(f"sac.{field}", lambda: dataclasses.replace(BASE, sac=SACConfig(**{field: value})))
