"""`python -m srlar_jax.evaluate`: deterministic episodes of a trained policy, optionally a video.

    python -m srlar_jax.evaluate --run runs/hopper-recover-1 --video hopper.mp4
    python -m srlar_jax.evaluate --run runs/ant-srlar --policy-seed 1 --episodes 8
    python -m srlar_jax.evaluate --pretrained shipped --env walker2d --steps 300 --video w.mp4
    python -m srlar_jax.evaluate --pretrained recovered --env ant --video ant.mp4
    python -m srlar_jax.evaluate --pretrained runs/h/pretrained --phase train

The policy is a run's final policy (``RUN_DIR/policy``, the SAC state of every seed; seed 0
unless ``--policy-seed``), its env, episode length and network widths read from
``RUN_DIR/config.json``; or a pretrained directory (``params/`` + ``pretrained.json``, as a run
writes into ``RUN_DIR/pretrained``), or ``shipped``: the policy shipped for ``--env``, or
``recovered``: the retrained policy shipped for ``--env`` (a full retraining run's result).

Episodes run in the recovery env by default (``--phase recover``: spawned out of distribution,
reward 0 while OOD) with the deterministic policy, as the trainer's evaluation does. It prints
each episode's return (OOD reward zeroed), its return with the task reward, its length and
whether, and after how many steps, it returned to the training distribution. The rollout is
one jit-compiled `jax.lax.scan` over the Brax env; the joint positions of every step come back
to the host once, after it. With ``--video`` the first episode is rendered with MuJoCo's
`mujoco.Renderer` (headless: EGL unless MUJOCO_GL says otherwise) from the env's own MuJoCo
model, by a camera that tracks the torso, and written to MP4 whole or not at all.

For notebooks, the pieces are pure functions:

    from srlar_jax import evaluate as ev
    pol = ev.load_run_policy("runs/h")                  # or ev.load_pretrained_policy("shipped", "hopper")
    env = ev.make_env(pol, "recover", num_steps=200)
    traj = ev.rollout(env, pol.sac, pol.policy_params, pol.normalizer, jax.random.PRNGKey(0),
                      num_steps=200, num_episodes=4)    # NumPy arrays, one device_get
    ev.summarize(traj)                                  # per-episode returns, return times
    frames = ev.render_frames(env.mj_model, ev.episode_qpos(traj, 0), width=320, height=240)
    ev.write_video("hopper.mp4", frames, fps=ev.real_time_fps(env))
"""

from __future__ import annotations

import os
import sys

# The GL backend of mujoco's Renderer is picked when mujoco is first imported: headless EGL on
# Linux unless the user chose one (envs imports mujoco below; macOS has no EGL backend).
if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import copy
import dataclasses
import json
import pathlib
import tempfile
import traceback
import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import srlar_jax
from srlar_jax import checkpoint, envs, methods
from srlar_jax.sac import SAC, SACConfig, make_sac


class EvaluateError(ValueError):
    """Input the evaluator cannot use; the CLI prints it on one line and exits with status 2."""


# ---------------------------------------------------------------------------------------------
# Loading a policy.


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """One policy ready to act: its networks, the `SAC` that runs them and where it came from."""

    env_name: str
    sac: SAC
    policy_params: Any
    normalizer: Any
    source: str  # a one-line description for the report
    episode_length: int  # the run's time limit, or envs.EPISODE_LENGTH for a pretrained dir
    method: str = "srlar"
    model: str = "brax"  # the env model it was trained on


def sac_config_from_dict(d: dict | None) -> SACConfig:
    """A `SACConfig` from its `dataclasses.asdict` form (config.json, pretrained.json): lists
    become tuples, fields this version does not know are ignored, missing ones default."""
    d = dict(d or {})
    names = {f.name for f in dataclasses.fields(SACConfig)}
    return SACConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()
                        if k in names})


def _sero_dropout(retrain: dict | None) -> float:
    from srlar_jax.config import SeroConfig

    return float(((retrain or {}).get("sero") or {}).get("dropout", SeroConfig().dropout))


def _env_sizes(env_name: str, model: str) -> tuple[int, int]:
    env = envs.make(env_name, "train", model=model)
    return env.observation_size, env.action_size


def load_run_policy(run_dir, seed_index: int = 0, env_name: str | None = None) -> LoadedPolicy:
    """Seed `seed_index`'s final policy of the run in `run_dir` (RUN_DIR/policy: the SAC state
    of every seed, stacked) with the env and networks of RUN_DIR/config.json. `env_name`
    overrides the run's env (its observation and action sizes must fit the checkpoint).

    Raises `EvaluateError` for a missing run directory or config.json, a run without a final
    policy, a seed the run does not have, and a checkpoint that does not fit the env and the
    network widths (e.g. trained on another env)."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise EvaluateError(f"run directory {run_dir} does not exist" if not run_dir.exists()
                            else f"{run_dir} is not a directory")
    try:
        saved = json.loads((run_dir / "config.json").read_text())
        cfg = saved["config"]
    except FileNotFoundError:
        raise EvaluateError(f"{run_dir} is not a run directory: no config.json") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise EvaluateError(f"cannot read {run_dir / 'config.json'}: {e!r}") from None
    policy_dir = run_dir / "policy"
    if not policy_dir.is_dir():
        raise EvaluateError(
            f"run {run_dir} has no final policy ({policy_dir} is missing): the run has not "
            "finished; continue it with `python -m srlar_jax.train --resume` or evaluate a "
            "pretrained directory with --pretrained")
    run_env = cfg.get("env")
    env_name = env_name or run_env
    if env_name not in envs.known_envs():
        raise EvaluateError(f"unknown env {env_name!r} (config.json of {run_dir}); known envs: "
                            f"{', '.join(envs.known_envs())}")
    method = (cfg.get("retrain") or {}).get("method", "srlar")
    model = cfg.get("model", "brax")  # runs from before the model switch ran on brax
    dropout = _sero_dropout(cfg.get("retrain")) if methods.is_sero(method) else 0.0
    sac_config = sac_config_from_dict(cfg.get("sac"))
    obs_size, action_size = _env_sizes(env_name, model)
    sac = make_sac(obs_size, action_size, sac_config, dropout)
    try:
        shapes = checkpoint.saved_shapes(policy_dir)
    except checkpoint.CheckpointError as e:
        raise EvaluateError(str(e)) from None
    num_seeds = (shapes.get("num_updates") or (0,))[0]
    if not num_seeds:
        raise EvaluateError(f"{policy_dir} is not a run's final policy (no per-seed num_updates)")
    if not 0 <= seed_index < num_seeds:
        raise EvaluateError(f"--policy-seed {seed_index}: run {run_dir} has {num_seeds} seed(s) "
                            f"(0 to {num_seeds - 1})")
    one = jax.eval_shape(sac.init, jax.random.PRNGKey(0))
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct((num_seeds,) + x.shape, x.dtype), one)
    try:
        state = checkpoint.restore_pytree(policy_dir, target)
    except checkpoint.CheckpointError as e:
        other = f" (the run's env is {run_env!r})" if run_env != env_name else ""
        raise EvaluateError(
            f"the policy in {policy_dir} does not fit env {env_name!r}{other} "
            f"({obs_size} observations, {action_size} actions, actor {list(sac_config.policy_hidden)}, "
            f"critic {list(sac_config.critic_hidden)}); was it trained on another env? {e}") from None
    pick = lambda tree: jax.tree.map(lambda x: jnp.asarray(x[seed_index]), tree)
    return LoadedPolicy(env_name, sac, pick(state.policy_params), pick(state.normalizer),
                        f"{policy_dir} (seed {seed_index} of {num_seeds}, phase "
                        f"{cfg.get('phase', '?')}"
                        + (f", method {method})" if cfg.get("phase") == "recover"
                           or methods.is_sero(method) else ")"),
                        int(cfg.get("episode_length", envs.EPISODE_LENGTH)), method, model)


def load_pretrained_policy(source, env_name: str | None = None, model: str = "sero"
                           ) -> LoadedPolicy:
    """The policy of a pretrained directory (params/ + pretrained.json) or, for
    ``source="shipped"``, SAC's one shipped for `env_name` on `model` (``"recovered"``: the
    retrained one shipped for it, `checkpoint.shipped_recovered_dir`). The network widths come from
    pretrained.json's "sac" entry (the defaults if it has none); `env_name` defaults to the
    directory's env and must match it. Raises `EvaluateError` for a missing directory, an env
    that does not match, and networks that do not fit."""
    if str(source) in ("shipped", "recovered"):
        if env_name is None:
            raise EvaluateError(f"--pretrained {source} needs --env (one of "
                                f"{', '.join(envs.known_envs())})")
        path = (checkpoint.shipped_dir(env_name, model=model) if source == "shipped"
                else checkpoint.shipped_recovered_dir(env_name, model))
        if source == "recovered" and not path.is_dir():
            raise EvaluateError(f"no retrained policy is shipped for {env_name!r} on model "
                                f"{model!r}; shipped: {', '.join(checkpoint.shipped())}")
    else:
        path = pathlib.Path(source)
    if not path.is_dir():
        raise EvaluateError(f"pretrained directory {path} does not exist")
    try:
        meta = json.loads((path / "pretrained.json").read_text())
    except FileNotFoundError:
        raise EvaluateError(f"{path} is not a pretrained directory: no pretrained.json (a run "
                            "writes one into run_dir/pretrained)") from None
    except (OSError, ValueError) as e:
        raise EvaluateError(f"cannot read {path / 'pretrained.json'}: {e!r}") from None
    env_name = env_name or meta.get("env")
    if env_name not in envs.known_envs():
        raise EvaluateError(f"unknown env {env_name!r} (of {path}); known envs: "
                            f"{', '.join(envs.known_envs())}")
    method = meta.get("method", "srlar")
    model = checkpoint.pretrained_model(meta)
    sac_config = sac_config_from_dict(meta.get("sac"))
    dropout = _sero_dropout(None) if methods.is_sero(method) else 0.0
    obs_size, action_size = _env_sizes(env_name, model)
    try:
        tree, meta = checkpoint.load_pretrained_dir(path, env_name, obs_size, action_size,
                                                    sac_config)
    except checkpoint.CheckpointError as e:
        raise EvaluateError(f"cannot use {path} for env {env_name!r}: {e}") from None
    ret = meta.get("eval/return")
    where = "normal-env" if meta.get("phase", "train") == "train" else "OOD-spawn"
    note = f", {where} eval return {ret:.1f}" if isinstance(ret, (int, float)) else ""
    return LoadedPolicy(env_name, make_sac(obs_size, action_size, sac_config, dropout),
                        jax.tree.map(jnp.asarray, tree["policy_params"]),
                        jax.tree.map(jnp.asarray, tree["normalizer"]),
                        f"{path} (pretrained, phase {meta.get('phase', '?')}{note})",
                        envs.EPISODE_LENGTH, method, model)


def make_env(policy: LoadedPolicy, phase: str = "recover", num_steps: int | None = None
             ) -> envs.RecoveryEnv:
    """The env `policy` acts in, in `phase`, with a time limit of `num_steps` (default the
    policy's episode length)."""
    return envs.make(policy.env_name, phase, int(num_steps or policy.episode_length), policy.model)


# ---------------------------------------------------------------------------------------------
# Rollout.


class Rollout(NamedTuple):
    """Deterministic episodes, time-major: T steps of N episodes (NumPy after `rollout`).

    Index t of `qpos`, `ood` and `returned` is the state after t steps (0: the reset state);
    index t of the others is step t+1's transition. An episode ends at its first `done`; the
    env does not reset itself, so entries after that are the stepped-on physics and are left
    out of every figure (`alive`)."""

    qpos: Any  # (T+1, N, nq) joint positions
    reward: Any  # (T, N) the phase's reward (OOD-zeroed in recovery)
    true_reward: Any  # (T, N) the task reward
    ood: Any  # (T+1, N) 1 outside the training distribution
    returned: Any  # (T+1, N) 1 once the episode has been in distribution
    done: Any  # (T, N) termination or truncation
    action: Any  # (T, N, action_size)

    @property
    def alive(self) -> np.ndarray:
        """(T, N): step t belongs to the episode (no done before it)."""
        done = np.asarray(self.done)
        return (np.cumsum(done, axis=0) - done) == 0


def make_rollout(env: envs.RecoveryEnv, sac: SAC, num_steps: int, num_episodes: int = 1):
    """A jit-compiled pure function (policy_params, normalizer, key) -> `Rollout` (device
    arrays) of `num_episodes` deterministic episodes of `num_steps` steps from fresh resets:
    `envs.rollout`, the trainer's evaluation loop, so the same key gives the trainer's
    episodes. Keep the returned function to reuse its compilation; `rollout` builds a new one
    on every call."""
    n, t = int(num_episodes), int(num_steps)
    if n < 1 or t < 1:
        raise ValueError(f"num_episodes and num_steps must be >= 1, got {n} and {t}")

    def run(policy_params, normalizer, key) -> Rollout:
        def act(obs, k):
            # The key only draws a dropout actor's masks (SeRO acts with dropout on).
            return sac.policy(policy_params, normalizer, obs, k, deterministic=True)

        def record(acc, a, s):
            return acc, (s.pipeline_state.q, s.reward, s.metrics["true_reward"], s.metrics["ood"],
                         s.info["returned"], s.done, a)

        state, _, (q, r, tr, ood, ret, done, a) = envs.rollout(env, act, key, n, t, record,
                                                                lambda state: None)
        first = lambda x0, xs: jnp.concatenate([x0[None], xs])
        return Rollout(first(state.pipeline_state.q, q), r, tr, first(state.metrics["ood"], ood),
                       first(state.info["returned"], ret), done, a)

    return jax.jit(run)


def rollout(env: envs.RecoveryEnv, sac: SAC, policy_params, normalizer, key, *,
            num_steps: int, num_episodes: int = 1) -> Rollout:
    """`num_episodes` deterministic episodes of up to `num_steps` steps in `env`, as NumPy
    arrays brought back with one `jax.device_get` after the compiled scan."""
    return jax.device_get(make_rollout(env, sac, num_steps, num_episodes)(
        policy_params, normalizer, key))


def summarize(traj: Rollout) -> list[dict]:
    """Per episode: "return" (the phase's reward: OOD-zeroed in recovery), "true_return" (task
    reward), "length" (steps until the first done, inclusive), "returned" (it was in the
    training distribution at some step of the episode, the reset state included) and
    "steps_to_return" (the first such step: 0 if it started in distribution, None if it never
    returned), as the trainer's evaluation counts them."""
    alive = traj.alive
    reward, true_reward = np.asarray(traj.reward), np.asarray(traj.true_reward)
    ret_after = (np.asarray(traj.returned)[1:] > 0) & alive  # returned after step t+1
    ret0 = np.asarray(traj.returned)[0] > 0
    out = []
    for i in range(alive.shape[1]):
        hits = np.flatnonzero(ret_after[:, i])
        steps = 0 if ret0[i] else (int(hits[0]) + 1 if len(hits) else None)
        out.append({"return": float(np.sum(reward[:, i] * alive[:, i])),
                    "true_return": float(np.sum(true_reward[:, i] * alive[:, i])),
                    "length": int(alive[:, i].sum()), "returned": steps is not None,
                    "steps_to_return": steps})
    return out


def mean_over_episodes(stats: list[dict]) -> dict:
    """`summarize`'s episodes together: the mean and std of "return", "num_returned" (episodes
    that returned) and "steps_to_return" (their mean over those; None if none returned)."""
    returns = [s["return"] for s in stats]
    back = [s["steps_to_return"] for s in stats if s["returned"]]
    return {"return": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "num_returned": len(back), "steps_to_return": float(np.mean(back)) if back else None}


def episode_qpos(traj: Rollout, episode: int = 0) -> np.ndarray:
    """(L+1, nq): the joint positions of episode `episode` from its reset state through its
    last step (L = its length)."""
    length = int(traj.alive[:, episode].sum())
    return np.asarray(traj.qpos)[:length + 1, episode]


# ---------------------------------------------------------------------------------------------
# Rendering.


def _ensure_headless_gl() -> None:
    """mujoco picks its GL backend at import; if it was imported before MUJOCO_GL was set (e.g.
    by another module) on a machine without a display, switch its Renderer to EGL."""
    from mujoco.rendering.classic import gl_context

    if (sys.platform.startswith("linux")
            and getattr(gl_context, "_MUJOCO_GL", None) in ("", "glfw", "enable", "enabled",
                                                            "on", "true", "1")
            and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")):
        import importlib

        os.environ["MUJOCO_GL"] = "egl"
        importlib.reload(gl_context)


def tracking_camera(mj_model: mujoco.MjModel, body: str = "torso", distance: float | None = None,
                    azimuth: float = 90.0, elevation: float = -15.0) -> mujoco.MjvCamera:
    """A free camera that follows `body` (the root body if the model has none of that name),
    looking from the side (azimuth 90: along +y at the x-z plane the planar tasks move in).
    `distance` defaults to 2.2 times the body tree's reach at the initial pose, at least 1.5 m."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    bid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, body)
    cam.trackbodyid = bid if bid >= 0 else 1
    if distance is None:
        data = mujoco.MjData(mj_model)
        mujoco.mj_kinematics(mj_model, data)
        bodies = mj_model.geom_bodyid > 0
        reach = (np.linalg.norm(data.geom_xpos[bodies] - data.xpos[cam.trackbodyid], axis=1)
                 + mj_model.geom_rbound[bodies])
        distance = max(1.5, 2.2 * float(reach.max(initial=0.5)))
    cam.distance, cam.azimuth, cam.elevation = float(distance), float(azimuth), float(elevation)
    return cam


def render_frames(mj_model: mujoco.MjModel, qpos_seq, *, width: int = 640, height: int = 480,
                  camera: mujoco.MjvCamera | None = None) -> np.ndarray:
    """(F, height, width, 3) uint8 RGB frames of the poses `qpos_seq` ((F, nq)), rendered
    headless with `mujoco.Renderer` by `camera` (default `tracking_camera(mj_model)`). Velocities
    are zero (they do not change the picture). `mj_model` is not modified: a copy gets a larger
    offscreen buffer if the frame needs one."""
    qpos_seq = np.asarray(qpos_seq, np.float64)
    if qpos_seq.ndim != 2 or qpos_seq.shape[1] != mj_model.nq:
        raise ValueError(f"qpos_seq must be (frames, {mj_model.nq}), got {qpos_seq.shape}")
    _ensure_headless_gl()
    model = mj_model
    if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
        model = copy.copy(mj_model)
        model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(height, model.vis.global_.offheight)
    camera = camera if camera is not None else tracking_camera(model)
    data = mujoco.MjData(model)
    frames = np.empty((len(qpos_seq), height, width, 3), np.uint8)
    renderer = mujoco.Renderer(model, height=height, width=width)
    try:
        for i, q in enumerate(qpos_seq):
            data.qpos[:] = q
            data.qvel[:] = 0.0
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            renderer.render(out=frames[i])
    finally:
        renderer.close()
    return frames


def real_time_fps(env: envs.RecoveryEnv) -> float:
    """Frames per second that play one env step per frame in real time (1 / env.dt)."""
    return float(1.0 / float(env.dt))


def check_video_path(path) -> pathlib.Path:
    """`path` if a video can be written there (an .mp4 in an existing, writable directory),
    else `EvaluateError` naming it. Checked before any compilation."""
    path = pathlib.Path(path)
    if path.suffix.lower() != ".mp4":
        raise EvaluateError(f"video path {path} must end in .mp4")
    parent = path.parent
    if not parent.is_dir():
        raise EvaluateError(f"cannot write video {path}: directory {parent} "
                            + ("is not a directory" if parent.exists() else "does not exist"))
    if path.is_dir():
        raise EvaluateError(f"cannot write video {path}: it is a directory")
    try:  # what write_video will do (os.access says yes to root on a read-only file system)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=f".{path.stem}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise EvaluateError(f"cannot write video {path}: directory {parent} is not writable "
                            f"({e.strerror or e})") from None
    return path


VIDEO_INSTALL = "pip install 'srlar_jax[video]' (from a checkout: pip install -e '.[video]')"


def check_video_dependencies() -> None:
    """Raises `EvaluateError` with the install command if imageio or its ffmpeg plugin
    (the optional `video` dependencies that `write_video` needs) cannot be imported."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError as e:
        raise EvaluateError(f"--video needs imageio with its ffmpeg plugin ({e}); install them "
                            f"with {VIDEO_INSTALL}") from None


def write_video(path, frames: np.ndarray, fps: float) -> pathlib.Path:
    """Writes `frames` ((F, H, W, 3) uint8, H and W even) as an H.264 MP4 at `fps`, whole or
    not at all: into a temporary file beside `path`, then renamed."""
    import imageio.v2 as imageio

    path = pathlib.Path(path)
    frames = np.asarray(frames, np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[1] % 2 or frames.shape[2] % 2:
        raise ValueError(f"frames must be (F, H, W, 3) with H and W even, got {frames.shape}")
    fd, tmp = srlar_jax.temp_file_beside(path, ".tmp.mp4")
    os.close(fd)
    try:
        # macro_block_size 2: H.264 with yuv420p needs even sizes; no resizing to 16s.
        with warnings.catch_warnings():
            # imageio starts ffmpeg as a subprocess (fork + exec at once): JAX's warning about
            # forking a multithreaded process does not apply.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
            with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", macro_block_size=2,
                                    ffmpeg_log_level="error") as w:
                for f in frames:
                    w.append_data(f)
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return path


# ---------------------------------------------------------------------------------------------
# Command line.


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m srlar_jax.evaluate",
        description="Deterministic episodes of a trained policy in the recovery env (return "
                    "with OOD reward zeroed, return to the training distribution), optionally "
                    "rendered to MP4.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="a run directory of `python -m srlar_jax.train` (its policy/)")
    src.add_argument("--pretrained", help='a pretrained directory (params/ + pretrained.json) '
                                          'or "shipped" / "recovered" (with --env): pi_pre '
                                          'or the retrained policy shipped for it')
    p.add_argument("--env", choices=envs.known_envs(), default=None,
                   help="the env (default: the run's or the pretrained directory's)")
    p.add_argument("--model", choices=envs.MODELS, default="sero",
                   help="with --pretrained shipped/recovered: the env model of the policy "
                        "(default sero)")
    p.add_argument("--policy-seed", type=int, default=0, help="which seed of the run (default 0)")
    p.add_argument("--phase", choices=envs.PHASES, default="recover",
                   help="recover (default: spawned out of distribution) or train (normal env)")
    p.add_argument("--episodes", type=int, default=1, help="episodes, run in parallel (default 1)")
    p.add_argument("--steps", type=int, default=None,
                   help="time limit per episode (default: the run's episode length, 1000 for a "
                        "pretrained directory)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the resets")
    p.add_argument("--video", default=None, help="render the first episode to this .mp4")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=None,
                   help="video frame rate (default: real time, 1 / env dt)")
    p.add_argument("--verbose", action="store_true",
                   help="show the dependencies' start-up messages (mujoco's \"Failed to import "
                        "warp\", Brax's maintenance warning)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command on `argv` (default sys.argv[1:]) and returns its exit status, 2 with
    one line on stderr for input it cannot use. Without `argv` (the command itself) a failure
    ends the process here (`srlar_jax.end_command`)."""
    command = argv is None
    args = _parser().parse_args(argv)
    try:
        status = _main(args)
    except EvaluateError as e:
        print(f"error: {e}", file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        if not command:
            raise
        print("error: interrupted", file=sys.stderr)
        status = 130
    except Exception:
        if not command:
            raise
        traceback.print_exc()
        status = 1
    if command and status != 0:
        srlar_jax.end_command(status)
    return status


def _main(args) -> int:
    if args.episodes < 1 or (args.steps is not None and args.steps < 1):
        raise EvaluateError("--episodes and --steps must be >= 1")
    if args.video is not None:
        if args.width < 16 or args.height < 16 or args.width % 2 or args.height % 2:
            raise EvaluateError(f"--width and --height must be even and >= 16, got "
                                f"{args.width}x{args.height}")
        if args.fps is not None and not args.fps > 0:
            raise EvaluateError(f"--fps must be > 0, got {args.fps}")
        video = check_video_path(args.video)
        check_video_dependencies()
    if args.run is not None:
        if args.policy_seed < 0:
            raise EvaluateError(f"--policy-seed must be >= 0, got {args.policy_seed}")
        policy = load_run_policy(args.run, args.policy_seed, args.env)
    else:
        policy = load_pretrained_policy(args.pretrained, args.env, args.model)
    steps = int(args.steps or policy.episode_length)
    env = make_env(policy, args.phase, steps)
    print(f"srlar_jax.evaluate: {policy.env_name} / phase {args.phase}: {args.episodes} "
          f"deterministic episode(s) of up to {steps} steps", flush=True)
    print(f"  policy {policy.source}", flush=True)
    traj = rollout(env, policy.sac, policy.policy_params, policy.normalizer,
                   jax.random.PRNGKey(args.seed), num_steps=steps, num_episodes=args.episodes)
    stats = summarize(traj)
    zeroed = " (OOD reward zeroed)" if args.phase == "recover" else ""
    for i, s in enumerate(stats):
        back = ("started in the training distribution" if s["steps_to_return"] == 0 else
                f"returned to the training distribution after {s['steps_to_return']} steps"
                if s["returned"] else "never returned to the training distribution")
        print(f"episode {i}: return {s['return']:.1f}{zeroed}, task-reward return "
              f"{s['true_return']:.1f}, length {s['length']}, {back}", flush=True)
    if len(stats) > 1:
        m = mean_over_episodes(stats)
        print(f"mean over {len(stats)} episodes: return {m['return']:.1f} +- "
              f"{m['return_std']:.1f}, returned fraction {m['num_returned'] / len(stats):.2f}"
              + (f", steps to return {m['steps_to_return']:.0f}" if m["num_returned"] else ""),
              flush=True)
    if args.video is not None:
        frames = render_frames(env.mj_model, episode_qpos(traj, 0), width=args.width,
                               height=args.height)
        fps = args.fps or real_time_fps(env)
        try:
            write_video(video, frames, fps)
        except OSError as e:
            raise EvaluateError(f"cannot write video {video}: {e}") from None
        print(f"video: {video} ({len(frames)} frames of episode 0, {args.width}x{args.height}, "
              f"{fps:g} fps)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
