"""Learning-curve plots (srlar_jax.plot) and policy evaluation / video (srlar_jax.evaluate).

Small on purpose: one shipped-policy rollout of 30 steps shared by the module, frames of 64x48,
fake run directories holding tiny random networks instead of trained runs.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import csv
import dataclasses
import json
import pathlib
import subprocess
import sys

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from srlar_jax import checkpoint, evaluate, plot
from srlar_jax.sac import SACConfig, make_sac

# imageio and the CLI tests start subprocesses (fork + exec), which JAX warns about needlessly.
pytestmark = pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")

ROOT = pathlib.Path(__file__).resolve().parents[1]
STEPS = 30
TINY_SAC = SACConfig(policy_hidden=(8, 8), critic_hidden=(8, 8))


def _cli(module, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout, check=False,
                          env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})


def _assert_usage_error(r, *names):
    """Exit status 2, one line on stderr naming each of `names`, no traceback."""
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.stderr
    for n in names:
        assert str(n) in lines[0], (n, lines[0])


# ---------------------------------------------------------------------------------------------
# plot


def _write_metrics(run_dir: pathlib.Path, phase="recover", seeds=2, chunks=5):
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(
        {"config": {"env": "hopper", "phase": phase, "num_seeds": seeds,
                    "retrain": {"method": "srlar"}}}))
    rng = np.random.default_rng(0)
    cols = ["chunk", "seed", "wall_time", "env_steps", "eval/return", "eval/true_return",
            "sac/q_mean", "sac/alpha", "sac/entropy"]
    if phase == "recover":
        cols += ["eval/returned_fraction", "eval/steps_to_return",
                 "eval/return_ratio_to_pretrained"]
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for c in range(1, chunks + 1):
            for s in range(seeds):
                frac = min(1.0, 0.2 * c + 0.1 * s)
                w.writerow({"chunk": c, "seed": s, "wall_time": 10.0 * c, "env_steps": 1000 * c,
                            "eval/return": 100 * c + rng.normal(0, 20),
                            "eval/true_return": 120 * c + rng.normal(0, 20),
                            "sac/q_mean": 5.0 * c, "sac/alpha": 0.5 ** c, "sac/entropy": -c,
                            "eval/returned_fraction": frac,
                            "eval/steps_to_return": 300 - 40 * c if frac > 0 else 0,
                            "eval/return_ratio_to_pretrained": 0.1 * c})


def _png_pixels(path):
    data = pathlib.Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return iio.imread(path)


def test_plot_run_writes_a_png_of_curves(tmp_path):
    run = tmp_path / "run"
    _write_metrics(run)
    out = plot.plot_run(run)
    assert out == run / "curves.png" and out.is_file()
    px = _png_pixels(out).astype(float)
    assert px.shape[0] > 200 and px.shape[1] > 600  # several panels
    assert px.std() > 10  # not a blank canvas
    assert not list(run.glob(".*tmp*"))  # written through a renamed temp file


def test_plot_training_phase_run_from_the_cli(tmp_path):
    run = tmp_path / "train-run"
    _write_metrics(run, phase="train", seeds=1, chunks=3)
    out = tmp_path / "fig.png"
    r = _cli("srlar_jax.plot", run, "--out", out)
    assert r.returncode == 0, r.stderr
    assert f"wrote {out}" in r.stdout and _png_pixels(out).std() > 10
    # Training phase: fewer panels (no recovery figures) -> a shorter figure than recovery's.
    rec = tmp_path / "rec-run"
    _write_metrics(rec, phase="recover", seeds=1, chunks=3)
    assert _png_pixels(plot.plot_run(rec)).shape[0] > _png_pixels(out).shape[0]


def test_plot_seed_curves_average_the_seeds():
    m = {"chunk": np.array([1, 1, 2, 2.0]), "seed": np.array([0, 1, 0, 1.0]),
         "env_steps": np.array([10, 10, 20, 20.0]), "y": np.array([1, 3, 5, np.nan])}
    x, mean, std, per_seed = plot.seed_curves(m, "y")
    np.testing.assert_allclose(x, [10, 20])
    np.testing.assert_allclose(mean, [2, 5])  # a NaN cell is left out
    np.testing.assert_allclose(std, [1, 0])
    assert sorted(per_seed) == [0, 1] and len(per_seed[1][1]) == 1


def test_plot_refuses_bad_input_with_exit_2(tmp_path):
    missing = tmp_path / "no-such-run"
    _assert_usage_error(_cli("srlar_jax.plot", missing), missing)
    no_csv = tmp_path / "no-csv"
    no_csv.mkdir()
    _assert_usage_error(_cli("srlar_jax.plot", no_csv), no_csv, "metrics.csv")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "metrics.csv").write_text("chunk,seed,eval/return\n")  # a header, no rows
    _assert_usage_error(_cli("srlar_jax.plot", empty), empty, "empty")
    with pytest.raises(plot.PlotError, match="does not exist"):
        plot.plot_run(missing)
    ok = tmp_path / "ok"
    _write_metrics(ok, chunks=1)
    with pytest.raises(plot.PlotError, match="does not exist"):
        plot.plot_run(ok, tmp_path / "no-dir" / "x.png")


# ---------------------------------------------------------------------------------------------
# evaluate: the shipped hopper, flipped, 30 steps (compiled once for the module)


@pytest.fixture(scope="module")
def shipped_hopper():
    pol = evaluate.load_pretrained_policy("shipped", "hopper", model="brax")
    env = evaluate.make_env(pol, "recover", STEPS)
    traj = evaluate.rollout(env, pol.sac, pol.policy_params, pol.normalizer,
                            jax.random.PRNGKey(0), num_steps=STEPS, num_episodes=1)
    return pol, env, traj


@pytest.fixture(scope="module")
def hopper_frames(shipped_hopper):
    _, env, traj = shipped_hopper
    return evaluate.render_frames(env.mj_model, evaluate.episode_qpos(traj, 0), width=64,
                                  height=48)


def test_rollout_is_one_scan_of_numpy_arrays(shipped_hopper):
    _, env, traj = shipped_hopper
    nq = env.mj_model.nq
    assert isinstance(traj.qpos, np.ndarray)  # brought back to the host
    assert traj.qpos.shape == (STEPS + 1, 1, nq) and traj.reward.shape == (STEPS, 1)
    assert traj.action.shape == (STEPS, 1, env.action_size)
    assert np.all(np.isfinite(traj.qpos))
    # The recovery spawn is out of distribution and the OOD reward is zeroed.
    assert traj.ood[0, 0] == 1 and traj.returned[0, 0] == 0
    assert np.all(traj.reward[traj.ood[1:] > 0] == 0)
    (s,) = evaluate.summarize(traj)
    assert s["length"] == int(traj.alive.sum()) and 1 <= s["length"] <= STEPS
    np.testing.assert_allclose(s["return"], traj.reward[:s["length"], 0].sum(), rtol=1e-5)
    assert s["returned"] == (s["steps_to_return"] is not None)


def test_summarize_counts_returns_like_the_trainer():
    done = np.array([[0, 0], [0, 0], [1, 0], [0, 0]], np.float32)
    returned = np.array([[0, 1], [0, 1], [1, 1], [1, 1], [1, 1]], np.float32)
    z = np.zeros((4, 2), np.float32)
    traj = evaluate.Rollout(qpos=np.zeros((5, 2, 3)), reward=np.ones((4, 2)), true_reward=z,
                            ood=1 - returned, returned=returned, done=done, action=z[..., None])
    a, b = evaluate.summarize(traj)
    assert a == {"return": 3.0, "true_return": 0.0, "length": 3, "returned": True,
                 "steps_to_return": 2}
    assert b["length"] == 4 and b["steps_to_return"] == 0  # started in distribution
    assert evaluate.episode_qpos(traj, 0).shape == (4, 3)


@pytest.mark.parametrize("phase, dropout", [("train", 0.0), ("recover", 0.5)])
def test_rollout_gives_the_trainers_evaluation_for_the_same_key(phase, dropout):
    # One loop (envs.rollout) behind both: evaluate's episodes of a policy and key are the
    # chunk evaluation's, so its figures match the metrics CSV's eval/ columns. The training
    # phase's resets are random; a dropout actor's actions draw on the key too.
    from srlar_jax import config as config_lib, train

    cfg = config_lib.preset("probe", "demo", phase, protocol="fast", num_eval_envs=8,
                            episode_length=40, sac=SACConfig(policy_hidden=(16,)))
    env = cfg.make_env()
    sac = make_sac(env.observation_size, env.action_size, cfg.sac, actor_dropout=dropout)
    state = sac.init(jax.random.PRNGKey(3))
    if phase == "recover":  # a bias on the torque's mean that turns 5 of the 8 over in time
        p = state.policy_params["params"]["MLP_0"]["Dense_1"]
        p["bias"] = p["bias"].at[1].set(1.4)
    ev, _ = train.make_evaluation(cfg, env, sac)
    key = jax.random.PRNGKey(7)
    m = jax.device_get(jax.jit(ev)(state, key))
    stats = evaluate.summarize(evaluate.rollout(env, sac, state.policy_params, state.normalizer,
                                                key, num_steps=40, num_episodes=8))
    mean = evaluate.mean_over_episodes(stats)
    assert mean["num_returned"] == 8 if phase == "train" else 0 < mean["num_returned"] < 8
    np.testing.assert_allclose(m["eval/return"], mean["return"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(m["eval/true_return"], np.mean([s["true_return"] for s in stats]),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(m["eval/episode_length"], np.mean([s["length"] for s in stats]))
    np.testing.assert_allclose(m["eval/returned_fraction"], mean["num_returned"] / 8)
    np.testing.assert_allclose(m["eval/steps_to_return"], mean["steps_to_return"], rtol=1e-6)


def test_render_frames_are_not_blank_and_follow_the_body(shipped_hopper, hopper_frames):
    _, env, traj = shipped_hopper
    q = evaluate.episode_qpos(traj, 0)
    frames = hopper_frames
    assert frames.shape == (len(q), 48, 64, 3) and frames.dtype == np.uint8
    assert min(f.astype(float).std() for f in frames) > 10
    assert np.abs(q[-1] - q[0]).max() > 0.05  # the body moved ...
    diff = np.abs(frames[-1].astype(float) - frames[0].astype(float)).mean()
    assert diff > 1.0  # ... and the picture shows it
    # Rendering is a pure function of the poses (and leaves the env's model unchanged).
    again = evaluate.render_frames(env.mj_model, q[:2], width=64, height=48)
    np.testing.assert_array_equal(again, frames[:2])
    assert env.mj_model.vis.global_.offwidth == 640


def test_render_frames_beyond_the_offscreen_buffer(shipped_hopper):
    _, env, traj = shipped_hopper
    big = evaluate.render_frames(env.mj_model, evaluate.episode_qpos(traj, 0)[:1], width=700,
                                 height=490)
    assert big.shape == (1, 490, 700, 3) and big.std() > 10
    assert env.mj_model.vis.global_.offwidth == 640  # a copy got the larger buffer


def test_write_video_reads_back_with_every_frame(tmp_path, hopper_frames):
    path = evaluate.write_video(tmp_path / "hopper.mp4", hopper_frames, fps=25)
    assert path.is_file()
    back = iio.imread(path, index=None)
    assert back.shape == hopper_frames.shape
    # Lossy, but the same pictures.
    assert np.abs(back.astype(float) - hopper_frames.astype(float)).mean() < 12
    assert [p.name for p in tmp_path.iterdir()] == ["hopper.mp4"]  # no temp file left


# ---------------------------------------------------------------------------------------------
# evaluate: run directories and the command line


def _fake_run(path: pathlib.Path, env_name="hopper", policy_env="hopper", seeds=2):
    """A run directory as the trainer leaves it (config.json + policy/), with tiny random
    networks for `policy_env`'s sizes and config.json naming `env_name`."""
    obs, act = evaluate._env_sizes(policy_env, "brax")  # config.json names no model: brax
    sac = make_sac(obs, act, TINY_SAC)
    states = jax.jit(jax.vmap(sac.init))(jax.random.split(jax.random.PRNGKey(1), seeds))
    path.mkdir(parents=True)
    checkpoint.save_pytree(path / "policy", states)
    (path / "config.json").write_text(json.dumps(
        {"config": {"env": env_name, "phase": "recover", "episode_length": 20,
                    "num_seeds": seeds, "retrain": {"method": "sac"},
                    "sac": dataclasses.asdict(TINY_SAC)}}))
    return states


def test_load_run_policy_picks_the_seed(tmp_path):
    states = _fake_run(tmp_path / "run")
    pol = evaluate.load_run_policy(tmp_path / "run", seed_index=1)
    assert pol.env_name == "hopper" and pol.episode_length == 20
    assert pol.sac.config.policy_hidden == (8, 8)
    for a, b in zip(jax.tree.leaves(pol.policy_params), jax.tree.leaves(states.policy_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[1])
    with pytest.raises(evaluate.EvaluateError, match="has 2 seed"):
        evaluate.load_run_policy(tmp_path / "run", seed_index=2)


def test_load_run_policy_explains_a_checkpoint_of_another_env(tmp_path):
    _fake_run(tmp_path / "run", env_name="walker2d", policy_env="hopper")
    with pytest.raises(evaluate.EvaluateError,
                       match=r"does not fit env 'walker2d'.*another env\?.*checkpoint has shape"):
        evaluate.load_run_policy(tmp_path / "run")
    (tmp_path / "unfinished").mkdir()
    (tmp_path / "unfinished" / "config.json").write_text(json.dumps({"config": {"env": "hopper"}}))
    with pytest.raises(evaluate.EvaluateError, match="no final policy"):
        evaluate.load_run_policy(tmp_path / "unfinished")


def test_evaluate_cli_runs_a_run_and_writes_its_video(tmp_path):
    _fake_run(tmp_path / "run", seeds=1)
    video = tmp_path / "out.mp4"
    r = _cli("srlar_jax.evaluate", "--run", tmp_path / "run", "--steps", 8, "--video", video,
             "--width", 64, "--height", 48, "--fps", 10)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "episode 0: return" in r.stdout and "(OOD reward zeroed)" in r.stdout
    assert "to the training distribution" in r.stdout
    frames = iio.imread(video, index=None)
    n = int(r.stdout.split("video: ")[1].split(" (")[1].split(" frames")[0])
    assert frames.shape == (n, 48, 64, 3) and 2 <= n <= 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mp4", "run"]


def test_evaluate_cli_refuses_bad_input_with_exit_2(tmp_path):
    missing = tmp_path / "no-such-run"
    _assert_usage_error(_cli("srlar_jax.evaluate", "--run", missing), missing)
    _fake_run(tmp_path / "run", seeds=1)
    no_dir = tmp_path / "no-dir" / "v.mp4"
    _assert_usage_error(_cli("srlar_jax.evaluate", "--run", tmp_path / "run", "--video", no_dir),
                        no_dir, "does not exist")
    if os.geteuid() == 0:  # root writes anywhere writable by mode; /proc refuses even root
        locked = pathlib.Path("/proc")
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
    _assert_usage_error(_cli("srlar_jax.evaluate", "--run", tmp_path / "run", "--video",
                             locked / "v.mp4"), locked / "v.mp4", "not writable")
    other = tmp_path / "other-env"
    _fake_run(other, env_name="walker2d", policy_env="hopper", seeds=1)
    _assert_usage_error(_cli("srlar_jax.evaluate", "--run", other), other / "policy",
                        "does not fit env 'walker2d'")


def test_plot_fractions_on_fixed_axes_labels_explained_and_method_panels(tmp_path):
    run = tmp_path / "run"
    _write_metrics(run, seeds=1, chunks=3)
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    extra = {"retrain/aux_reward": 0.3, "retrain/aux_reward_applied": 0.1, "encoder/loss": 2.0,
             "retrain/positive_fraction": 0.25, "sac/kl_to_pretrained": 0.5}
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) + list(extra))
        w.writeheader()
        for r in rows:  # no eval episode returned: the fraction is 0 throughout
            w.writerow({**r, **extra, "eval/returned_fraction": 0.0})
    (run / "config.json").write_text(json.dumps(
        {"config": {"env": "ant", "phase": "recover", "num_seeds": 1,
                    "retrain": {"method": "srlar"}}}))
    fig = plot.figure(run)
    axes = {ax.get_title(): ax for ax in fig.axes if ax.get_title()}
    assert axes["returned to the training distribution"].get_ylim() == (-0.02, 1.02)
    assert axes["SRL-AR: labelled rows in B+"].get_ylim() == (-0.02, 1.02)
    for title in ("SRL-AR: aux reward (Eq. 2)", "SRL-AR: encoder loss (Eq. 1)",
                  "KL to pi_pre (Eq. 3)"):
        assert title in axes
    assert "SeRO: uncertainty u(s)" not in axes  # no sero/uncertainty column
    legend = [t.get_text() for t in axes["eval return (OOD reward 0)"].get_legend().get_texts()]
    assert legend == [plot.LABELS["eval/return"], plot.LABELS["eval/true_return"]]
    texts = "\n".join(t.get_text() for ax in fig.axes for t in ax.texts)
    assert "ratio: eval return / pi_pre's normal-env return" in texts
    assert "B+:" in texts
    # A constant series gets a range around its value, not matplotlib's +-0.04 about it.
    lo, hi = axes["SRL-AR: encoder loss (Eq. 1)"].get_ylim()
    assert lo < 2.0 < hi and hi - lo > 0.15


def test_plot_of_a_run_of_several_methods_draws_each_methods_seed_mean(tmp_path):
    run = tmp_path / "run"
    _write_metrics(run, seeds=4, chunks=3)
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["method"] + list(rows[0]))
        w.writeheader()
        for r in rows:  # seeds 0-1 srlar (return = 1000 x chunk), 2-3 sac (0)
            srlar = int(r["seed"]) < 2
            w.writerow({**r, "method": "srlar" if srlar else "sac",
                        "eval/return": 1000.0 * int(r["chunk"]) if srlar else 0.0})
    ax = {a.get_title(): a for a in plot.figure(run).axes}["eval return (OOD reward 0)"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["srlar", "sac"]
    means = {ln.get_label(): ln.get_ydata() for ln in ax.get_lines() if ln.get_label() in ("srlar", "sac")}
    np.testing.assert_allclose(means["srlar"], [1000, 2000, 3000])
    np.testing.assert_allclose(means["sac"], [0, 0, 0])


def test_plot_title_names_each_method_of_a_methods_run(tmp_path):
    from srlar_jax import plot

    def title(retrain, num_seeds):
        (tmp_path / "config.json").write_text(json.dumps({"config": {
            "env": "ant", "phase": "recover", "num_seeds": num_seeds, "retrain": retrain}}))
        return plot._run_title(tmp_path)[0]

    assert title({"method": "srlar", "methods": ["srlar", "sac"]}, 10).endswith(
        "ant / phase recover / methods srlar, sac / 5 seed(s) each")
    assert title({"method": "srlar", "methods": ["srlar", "srlar"], "kl_betas": [0.1, 0.01]},
                 4).endswith("methods srlar beta 0.1, srlar beta 0.01 / 2 seed(s) each")
    assert title({"method": "sero", "methods": []}, 5).endswith(
        "ant / phase recover / method sero / 5 seed(s)")


def test_mean_over_episodes_counts_only_the_episodes_that_returned():
    from srlar_jax import evaluate

    stats = [{"return": 10.0, "returned": True, "steps_to_return": 20},
             {"return": 0.0, "returned": False, "steps_to_return": None},
             {"return": 50.0, "returned": True, "steps_to_return": 40}]
    m = evaluate.mean_over_episodes(stats)
    assert m["return"] == 20.0 and np.isclose(m["return_std"], np.std([10.0, 0.0, 50.0]))
    assert m["num_returned"] == 2 and m["steps_to_return"] == 30.0
    assert evaluate.mean_over_episodes(stats[1:2])["steps_to_return"] is None
