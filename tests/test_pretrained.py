"""The shipped training-phase policies load into the default networks and act sensibly."""

import json
import re

import jax
import numpy as np
import pytest

from srlar_jax import checkpoint, config as config_lib, envs, evaluate, runner
from srlar_jax.sac import SACConfig, make_sac


def _sizes(name, model="brax"):
    env = envs.make(name, "train", model=model)
    return env, env.observation_size, env.action_size


def _shipped(method):
    return [(t, m) for m in envs.MODELS for t in envs.TASKS
            if checkpoint.shipped_dir(t, method, m).exists()]


@pytest.mark.parametrize("name,model", _shipped("srlar"))
def test_shipped_policy_loads_with_its_metadata(name, model):
    env, obs, act = _sizes(name, model)
    tree, meta = checkpoint.load_pretrained(name, obs, act, SACConfig(), model=model)
    assert meta["env"] == name and meta["phase"] == "train"
    assert checkpoint.pretrained_model(meta) == model
    assert {"command", "env_steps", "eval/return", "device_kind"} <= set(meta)
    assert np.all(np.isfinite(jax.tree.leaves(tree)[0]))


def test_every_task_ships_its_brax_policies():
    assert _shipped("srlar") >= [(t, "brax") for t in envs.TASKS]
    assert set(_shipped("sero")) >= ({(t, "brax") for t in envs.TASKS}
                                     | {("ant", "sero"), ("hopper", "sero")})


@pytest.mark.parametrize("name,model", _shipped("sero"))
def test_shipped_sero_policy_loads_with_its_variance_map(name, model):
    # SeRO's dropout pi_pre of each task shipped (`<model>/<env>-sero`): its networks fit the
    # default SAC, and its variance map m_j was recorded over the training iterations (no
    # stale-map warning), one positive entry per last hidden unit.
    import json
    import warnings

    env, obs, act = _sizes(name, model)
    path = checkpoint.shipped_dir(name, "sero", model)
    tree, meta = checkpoint.load_pretrained_dir(path, name, obs, act, SACConfig())
    assert meta["method"] == "sero" and meta["phase"] == "train"
    assert checkpoint.pretrained_model(meta) == model
    assert np.all(np.isfinite(jax.tree.leaves(tree)[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", checkpoint.StaleVarianceMapWarning)
        vm = checkpoint.sero_variance_max(json.loads((path / "pretrained.json").read_text()),
                                          path.name, SACConfig())
    assert len(vm) == SACConfig().policy_hidden[-1] and min(vm) > 0


def test_shipped_policy_of_other_widths_is_refused():
    env, obs, act = _sizes("ant")
    with pytest.raises(checkpoint.CheckpointError, match="config expects.*pass --sac.policy-hidden "
                       "256 256 --sac.critic-hidden 256 256$"):
        checkpoint.load_pretrained("ant", obs, act, SACConfig(policy_hidden=(64, 64)),
                                   model="brax")
    with pytest.raises(checkpoint.CheckpointError, match="shipped: brax/ant, brax/ant-sero"):
        checkpoint.load_pretrained("humanoid", obs, act, SACConfig())
    with pytest.raises(checkpoint.CheckpointError, match="policy of env 'hopper', not 'ant'"):
        checkpoint.load_pretrained_dir(checkpoint.shipped_dir("hopper", model="brax"), "ant",
                                       obs, act, SACConfig())


def test_pretrained_ant_walks_forward_on_the_cpu():
    # Independent of the GPU run that made it: 150 steps of the deterministic policy in the
    # normal env, on this machine.
    env, obs, act = _sizes("ant")
    tree, meta = checkpoint.load_pretrained("ant", obs, act, SACConfig(), model="brax")
    sac = make_sac(obs, act, SACConfig())

    @jax.jit
    def rollout(key):
        state = jax.vmap(env.reset)(jax.random.split(key, 4))

        def one(s, _):
            a = sac.policy(tree["policy_params"], tree["normalizer"], s.obs, deterministic=True)
            s = jax.vmap(env.step)(s, a)
            return s, (s.metrics["forward_velocity"], s.done)

        return jax.lax.scan(one, state, None, length=150)[1]

    vel, done = jax.device_get(rollout(jax.random.PRNGKey(0)))
    alive = np.cumsum(done, axis=0) == 0
    assert alive[:100].all()  # no flip in the first 100 steps
    assert vel[50:][alive[50:]].mean() > 1.0  # m/s: it walks, it does not just stand


def test_warm_start_loads_the_networks_into_every_seed():
    # On the probe task (its step compiles in seconds): networks of another key, with a
    # normaliser that has seen 1000 observations, in the tree format load_pretrained returns.
    from srlar_jax import config as config_lib, networks, train

    cfg = config_lib.preset("probe", "demo", protocol="fast", num_envs=2, min_replay_size=4,
                            num_seeds=2, sac=SACConfig())
    env, obs, act = _sizes("probe", "point")
    tree = checkpoint.pretrained_networks(make_sac(obs, act, cfg.sac).init(jax.random.PRNGKey(7)))
    seen = jax.random.normal(jax.random.PRNGKey(8), (1000, obs))
    tree["normalizer"] = networks.RunningStats.init(obs).update(seen)
    trainer = train.make_trainer(cfg, tree)
    rs = jax.jit(jax.vmap(trainer.init))(train.seed_keys(cfg))
    for i in range(2):
        jax.tree.map(np.testing.assert_array_equal,
                     jax.tree.map(lambda x: x[i], rs.sac.policy_params), tree["policy_params"])
    # The normaliser carries on from the pretrained statistics (prefill data merged in).
    assert float(rs.sac.normalizer.count[0]) > float(tree["normalizer"].count)


def test_cli_refuses_a_warm_start_that_does_not_fit(tmp_path):
    import subprocess
    import sys

    run = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "srlar_jax.train", "--env", "ant", "--phase", "train",
                        "--size", "demo", "--model", "brax", "--init-from", "shipped",
                        "--run-dir", str(run)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stderr
    assert "config expects" in r.stderr and "checkpoint has shape" in r.stderr
    assert not run.exists()
    r = subprocess.run([sys.executable, "-m", "srlar_jax.train", "--env", "ant", "--phase", "train",
                        "--size", "demo", "--init-from", str(tmp_path), "--run-dir", str(run)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "no pretrained.json" in r.stderr


def test_shipped_recovered_ant_turns_over_from_the_flipped_spawn():
    # The SRL-AR policy retrained on a GPU (sero Ant), which the CPU demonstration shows: its
    # metadata says what it is, and from the flipped spawn it is back in the training
    # distribution within 40 steps (21 on the GPU), here through the demonstration's own lines.
    path = checkpoint.shipped_recovered_dir("ant", "sero")
    meta = json.loads((path / "pretrained.json").read_text())
    assert (meta["env"], meta["model"], meta["phase"], meta["method"]) == ("ant", "sero",
                                                                           "recover", "srlar")
    assert meta["eval/returned_fraction"] == 1.0
    lines = runner.recovered_lines(config_lib.preset("ant", "demo", "recover"), 4147.0,
                                   episodes=1, num_steps=40)
    back = re.search(r"in 1 of 1 episodes, after (\d+) steps", lines[0])
    assert back and int(back.group(1)) < 40, lines
    assert "--pretrained recovered --env ant" in lines[1]
    assert runner.recovered_lines(config_lib.preset("hopper", "demo", "recover"), None) == []


def test_recovered_needs_an_env_with_a_retrained_policy():
    with pytest.raises(evaluate.EvaluateError, match="needs --env"):
        evaluate.load_pretrained_policy("recovered")
    with pytest.raises(evaluate.EvaluateError, match="no retrained policy is shipped"):
        evaluate.load_pretrained_policy("recovered", "hopper")


def test_load_finds_the_shipped_pi_pre_and_what_its_method_needs(capsys, tmp_path):
    from srlar_jax import pretrained

    cfg = config_lib.preset("ant", "demo", "recover")  # the paper setting: the sero model
    nets, meta = pretrained.load("shipped", cfg)
    out = capsys.readouterr().out
    # No SAC pi_pre is shipped for the sero Ant: SeRO's actor stands in, without its anchor set.
    assert "using SeRO's dropout actor" in out and "rolling one out at init" in out
    assert {"policy_params", "normalizer"} <= set(nets) and "anchor_set" not in nets
    assert "sero_variance_max" not in nets and meta["env"] == "ant"
    sero = config_lib.preset("ant", "demo", "recover", method="sero")
    assert "sero_variance_max" in pretrained.load("shipped", sero).networks
    with pytest.raises(checkpoint.CheckpointError, match="no such directory"):
        pretrained.check(str(tmp_path / "none"), cfg)
    with pytest.raises(checkpoint.CheckpointError, match="no pretrained.json"):
        pretrained.check(str(tmp_path), cfg)
