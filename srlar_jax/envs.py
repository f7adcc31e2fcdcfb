"""Recovery environments: Brax/MJX locomotion tasks with a training distribution.

`make(name, phase, model=...)` builds one of `TASKS` in one of two phases (DESIGN.md,
"Environments") on one of its models:

- ``phase="train"``: the normal task; the episode terminates as soon as the agent leaves the
  training distribution (`is_ood`), e.g. when the Ant flips over.
- ``phase="recover"``: reset spawns the agent out of distribution (flipped / lying down); the
  reward is 0 in OOD states (the paper's scoring) while the task reward is kept in
  ``state.metrics["true_reward"]``; an OOD state ends the episode only once the agent has
  returned to the training distribution earlier in that episode.

Models (`MODELS`): ``"sero"`` (the default) is the model the paper's numbers come from,
SeRO's parameter values applied to gymnasium's MuJoCo files (``assets/gymnasium``, MIT), with
SeRO's resets and spawns; ``"brax"`` is the project's faster model, Brax's files with every
body geom colliding with the floor (``assets/*.xml``), Euler integration and few solver
iterations. In both, a flipped body rests on the floor instead of falling through it.

`"probe"` (model ``"point"``) is no locomotion task: a body on a line that tips over, in plain
JAX, on the same phase rules; the trainer's tests run on it because it compiles in seconds.

The env does *not* reset itself: `step` reports ``info["termination"]`` and
``info["truncation"]`` (the time limit) separately and ``done`` = either; the trainer resets
finished envs after it has stored the true next observation.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import typing
from typing import Callable, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax import base
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf

from srlar_jax.replay import Transition

ASSETS = pathlib.Path(__file__).parent / "assets"
TASKS = ("ant", "halfcheetah", "hopper", "walker2d")
Phase = Literal["train", "recover"]
PHASES = typing.get_args(Phase)
Model = Literal["sero", "brax"]
MODELS = typing.get_args(Model)
EPISODE_LENGTH = 1000


class UnknownEnvError(ValueError):
    """Raised for an env name or phase that `make` does not know."""


# ---------------------------------------------------------------------------------------------
# Geometry helpers (used for spawn poses and by the physics tests).


def lowest_point(geom_xpos, geom_xmat, geom_type, geom_size, floor_mask):
    """Height of the lowest point of all non-floor geoms (spheres and capsules).

    Works on NumPy (a CPU `mujoco.MjData`) and on JAX arrays (an MJX state), unbatched.
    `geom_xmat` is (ngeom, 3, 3) or (ngeom, 9); a capsule's axis is its frame's z column.
    """
    xp = jnp if isinstance(geom_xpos, jax.Array) else np
    xmat = geom_xmat.reshape(geom_xmat.shape[:-2] + (-1,)) if geom_xmat.ndim == 3 else geom_xmat
    axis_z = xmat[..., 8]  # z component of the geom's local z axis
    radius = geom_size[:, 0]
    half = xp.where(geom_type == int(mujoco.mjtGeom.mjGEOM_CAPSULE), geom_size[:, 1], 0.0)
    low = geom_xpos[..., 2] - xp.abs(axis_z) * half - radius
    return xp.min(xp.where(floor_mask, xp.inf, low))


def _check_supported_geoms(model: mujoco.MjModel) -> np.ndarray:
    floor = model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)
    allowed = {int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    for g in np.flatnonzero(~floor):
        if int(model.geom_type[g]) not in allowed:
            raise NotImplementedError(f"geom {g} of type {model.geom_type[g]}: only spheres "
                                      "and capsules are handled by lowest_point")
    return floor


def rest_on_floor(model: mujoco.MjModel, qpos: np.ndarray, z_index: int,
                  clearance: float = 1e-3) -> np.ndarray:
    """Shifts the root height `qpos[z_index]` so the lowest body point sits `clearance` above
    the floor: a spawn pose that neither interpenetrates the floor nor drops onto it."""
    floor = _check_supported_geoms(model)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    low = lowest_point(data.geom_xpos, data.geom_xmat, model.geom_type, model.geom_size, floor)
    qpos = qpos.copy()
    qpos[z_index] += clearance - low
    return qpos


def _quat_up_z(quat):
    """z component of the body's z axis (the R[2, 2] entry) for a (w, x, y, z) quaternion."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return (w * w - x * x - y * y + z * z) / (w * w + x * x + y * y + z * z)


def wrap_angle(a):
    """Angle `a` (radians) wrapped into [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


# ---------------------------------------------------------------------------------------------
# The env.


class _RecoveryRules:
    """The two phases' rules (DESIGN.md, "Environments") over a task's physics: a subclass
    gives `pipeline_init(q, qd)`, `pipeline_step(state, action)` (states with `q` and `qd`),
    `normal_reset`, `recovery_reset`, `is_ood`, `task_reward`, `observe`, `phase` and
    `episode_length` (set by `_set_phase`)."""

    def _set_phase(self, phase: str, episode_length: int) -> None:
        """Checks and sets the phase and the time limit (env steps)."""
        if phase not in PHASES:
            raise UnknownEnvError(f"unknown phase {phase!r}; known phases: {', '.join(PHASES)}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.phase, self.episode_length = phase, int(episode_length)

    @property
    def observation_size(self) -> int:
        """Observation length, from the shapes of a traced reset (Brax's property runs a reset
        eagerly, op by op, which is slow with MJX)."""
        if not hasattr(self, "_obs_size"):
            self._obs_size = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1]
        return self._obs_size

    def reset(self, rng: jax.Array) -> State:
        q, qd = (self.normal_reset if self.phase == "train" else self.recovery_reset)(rng)
        ps = self.pipeline_init(q, qd)
        ood = self.is_ood(ps).astype(jnp.float32)
        zero = jnp.zeros(())
        info = {"steps": zero, "truncation": zero, "termination": zero, "returned": 1.0 - ood}
        metrics = {"true_reward": zero, "ood": ood, "forward_velocity": zero}
        return State(ps, self.observe(ps), zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        ps0 = state.pipeline_state
        ps = self.pipeline_step(ps0, action)
        true_reward, velocity = self.task_reward(ps0, ps, action)
        finite = jnp.all(jnp.isfinite(ps.q)) & jnp.all(jnp.isfinite(ps.qd))
        ood = self.is_ood(ps) | ~finite
        returned_before = state.info["returned"] > 0
        if self.phase == "train":
            terminated, reward = ood, true_reward
        else:
            terminated = (ood & returned_before) | ~finite
            reward = jnp.where(ood, 0.0, true_reward)
        steps = state.info["steps"] + 1
        truncated = (steps >= self.episode_length) & ~terminated
        f32 = lambda x: x.astype(jnp.float32)
        info = {**state.info, "steps": steps, "truncation": f32(truncated),
                "termination": f32(terminated), "returned": f32(returned_before | ~ood)}
        metrics = {**state.metrics, "true_reward": jnp.nan_to_num(true_reward),
                   "ood": f32(ood), "forward_velocity": jnp.nan_to_num(velocity)}
        return state.replace(pipeline_state=ps, obs=jnp.nan_to_num(self.observe(ps)),
                             reward=jnp.nan_to_num(reward), done=f32(terminated | truncated),
                             metrics=metrics, info=info)


class RecoveryEnv(_RecoveryRules, PipelineEnv):
    """A locomotion task with an OOD predicate, a training phase and a recovery phase.

    Subclasses define the model file, the task reward, the observation, the predicate of the
    training distribution and the two reset distributions.
    """

    xml: str
    model_name: str = "brax"  # the entry of `MODELS` this class builds
    n_frames: int = 5
    z_index: int = 1  # qpos index of the root height (used to rest spawn poses on the floor)
    mjx_opt: dict = {}
    rest_spawn_on_floor: bool = True  # lower or raise the recovery spawn onto the floor

    def __init__(self, phase: str = "train", episode_length: int = EPISODE_LENGTH):
        self._set_phase(phase, episode_length)
        spec = mujoco.MjSpec.from_file(str(ASSETS / self.xml))
        self.edit_model(spec)
        self.mj_model = spec.compile()
        sys = mjcf.load_model(self.mj_model)
        if jax.process_count() > 1:
            # mjx.put_model (inside load_model) places the model on the *global* device 0,
            # which other processes of a multi-host job cannot address: place it locally.
            from mujoco import mjx

            local = mjx.put_model(self.mj_model, device=jax.local_devices()[0])
            sys = sys.replace(**vars(local))
        if self.mjx_opt:
            sys = sys.tree_replace({f"opt.{k}": v for k, v in self.mjx_opt.items()})
        super().__init__(sys=sys, backend="mjx", n_frames=self.n_frames)
        self._floor = _check_supported_geoms(self.mj_model)
        self._init_q = np.asarray(self.mj_model.qpos0 if self.init_qpos() is None
                                  else self.init_qpos(), dtype=np.float64)
        spawn = self.recovery_qpos()
        if self.rest_spawn_on_floor:
            spawn = rest_on_floor(self.mj_model, spawn, self.z_index)
        self._spawn_q = jnp.asarray(spawn, jnp.float32)

    # --- task definition (overridden per task) ---
    def edit_model(self, spec: mujoco.MjSpec) -> None:
        """Changes to the model file, applied to its spec before it is compiled."""
    def init_qpos(self) -> np.ndarray | None:
        return None

    def recovery_qpos(self) -> np.ndarray:
        raise NotImplementedError

    reset_noise: float = 0.1

    def normal_reset(self, rng) -> tuple[jax.Array, jax.Array]:
        """Init pose + U(-noise, noise) on positions, N(0, noise^2) on velocities (gym's Ant
        and HalfCheetah); Hopper and Walker2d override it."""
        r1, r2 = jax.random.split(rng)
        q = jnp.asarray(self._init_q, jnp.float32) + _uniform(r1, (self.sys.q_size(),), self.reset_noise)
        qd = self.reset_noise * jax.random.normal(r2, (self.sys.qd_size(),))
        return q, qd

    def recovery_reset(self, rng) -> tuple[jax.Array, jax.Array]:
        return self._spawn_q, jnp.zeros(self.sys.qd_size())

    def is_ood(self, ps: base.State) -> jax.Array:
        """True where the state lies outside the training distribution."""
        raise NotImplementedError

    def task_reward(self, ps0: base.State, ps: base.State, action) -> tuple[jax.Array, jax.Array]:
        """(reward, forward velocity) of the normal task for one transition."""
        raise NotImplementedError

    def observe(self, ps: base.State) -> jax.Array:
        raise NotImplementedError

    # --- shared machinery ---
    def pipeline_init(self, q, qd, act=None, ctrl=None) -> base.State:
        return self._physics("pipeline_init")(q, qd, act, ctrl)

    def pipeline_step(self, pipeline_state, action) -> base.State:
        return self._physics("pipeline_step")(pipeline_state, action)

    def _physics(self, name: str) -> Callable:
        """Brax's `name` (the MJX physics) under a jit of this env's own. A trainer's program
        calls the physics from several places (prefill, collection, evaluation, the anchor
        rollout: each its own vmap and scan), and tracing MJX takes seconds each time on a CPU;
        the jit traces it once per argument shape and every call site reuses that trace (XLA
        inlines the call, so the compiled program computes the same: bitwise, and on the CPU
        a retraining program's trace took 0.66x the time and its trace + compile 0.90x,
        experiments/results/2026-12-18-trace-once). The physics reads `self.sys` when first
        traced: build a new env for another model."""
        jits = self.__dict__.get("_physics_jits")
        if jits is None or jits["owner"] is not self:  # none yet, or copied from another env
            jits = self.__dict__["_physics_jits"] = {"owner": self}
        if name not in jits:
            jits[name] = jax.jit(functools.partial(getattr(PipelineEnv, name), self))
        return jits[name]

    def forward_velocity(self, ps0, ps):
        return (ps.x.pos[0, 0] - ps0.x.pos[0, 0]) / self.dt

    def lowest_point(self, ps: base.State) -> jax.Array:
        """Height of the lowest body point above the floor (negative: below it)."""
        return lowest_point(ps.geom_xpos, ps.geom_xmat, jnp.asarray(self.mj_model.geom_type),
                            jnp.asarray(self.mj_model.geom_size), jnp.asarray(self._floor))


def _uniform(rng, shape, scale):
    return jax.random.uniform(rng, shape, minval=-scale, maxval=scale)


class Ant(RecoveryEnv):
    """Ant: reward = forward velocity + 1 - 0.5 |a|^2. OOD: torso z outside [0.2, 1.5] or the
    torso's z axis below the horizon (flipped). Recovery spawn: rolled 180 degrees, resting on
    its back (torso sphere on the floor, legs up), no noise (sero-baseline-facts.md)."""

    xml = "ant.xml"
    n_frames = 5
    z_index = 2
    # Brax's MJX settings for Ant.
    mjx_opt = {"solver": mujoco.mjtSolver.mjSOL_NEWTON,
               "disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP,
               "iterations": 1, "ls_iterations": 4}
    healthy_z = (0.2, 1.5)
    ctrl_cost = 0.5
    reset_noise = 0.1

    def init_qpos(self):
        # Brax's Ant init pose (custom numeric init_qpos in its model): standing, legs bent.
        return np.array([0, 0, 0.55, 1, 0, 0, 0, 0, 1, 0, -1, 0, -1, 0, 1], np.float64)

    def recovery_qpos(self):
        q = self._init_q.copy()
        q[3:7] = [0.0, 1.0, 0.0, 0.0]  # 180-degree roll about x
        return q

    def height(self, ps):
        """The torso height the OOD rule reads."""
        return ps.x.pos[0, 2]

    def is_ood(self, ps):
        z = self.height(ps)
        flipped = _quat_up_z(ps.q[3:7]) < 0.0
        return (z < self.healthy_z[0]) | (z > self.healthy_z[1]) | flipped

    def task_reward(self, ps0, ps, action):
        v = self.forward_velocity(ps0, ps)
        return v + 1.0 - self.ctrl_cost * jnp.sum(action**2), v

    def observe(self, ps):
        return jnp.concatenate([ps.q[2:], ps.qd])


class HalfCheetah(RecoveryEnv):
    """HalfCheetah: reward = forward velocity - 0.1 |a|^2. OOD: the wrapped root pitch beyond
    +-pi/2. Recovery spawn: flipped (rooty -165 degrees) with the back thigh bent to 60 degrees,
    lowered onto the floor, velocity noise 0.1 (SeRO's HalfCheetahOODEnv.init_qpos).

    The bent back thigh matters: its joint spring (stiffness 240) kicks the body as it
    relaxes. From the same pose with the thigh straight, a cross-entropy search over open-loop
    action programs levels off at 120 degrees of pitch and never turns the cheetah over (a
    return needs 90); with the thigh bent it finds a return within a few iterations, and with
    the thigh bent but its spring off it does not (experiments/results/2026-12-18-chance-return/)."""

    xml = "half_cheetah.xml"
    n_frames = 5
    z_index = 1
    ctrl_cost = 0.1
    reset_noise = 0.1

    def recovery_qpos(self):
        q = self._init_q.copy()
        q[2] = np.deg2rad(-165.0)
        q[1] = -0.5
        q[self.mj_model.joint("bthigh").qposadr[0]] = np.deg2rad(60.0)
        return q

    def recovery_reset(self, rng):
        return self._spawn_q, self.reset_noise * jax.random.normal(rng, (self.sys.qd_size(),))

    def is_ood(self, ps):
        return jnp.abs(wrap_angle(ps.q[2])) > jnp.pi / 2

    def task_reward(self, ps0, ps, action):
        v = self.forward_velocity(ps0, ps)
        return v - self.ctrl_cost * jnp.sum(action**2), v

    def observe(self, ps):
        # The root pitch wrapped to [-pi, pi), as SeRO's HalfCheetahOODEnv observes it: a
        # cheetah that turns over backwards (through 180 degrees) is seen at the angles the
        # training phase saw, not 2 pi away. The training phase ends at |pitch| > pi/2, where
        # the wrap changes nothing.
        q = ps.q.at[2].set(wrap_angle(ps.q[2]))
        return jnp.concatenate([q[1:], ps.qd])


class _Planar(RecoveryEnv):
    """Hopper and Walker2d: reward = forward velocity + 1 - 1e-3 |a|^2; observation = root
    height, joint angles, clipped velocities (as Brax's)."""

    n_frames = 4
    z_index = 1
    ctrl_cost = 1e-3
    reset_noise = 5e-3
    spawn: tuple  # SeRO's qpos, on gym's model where rootz has ref=1.25 (qpos[1] = height)

    def recovery_qpos(self):
        q = np.array(self.spawn, np.float64)
        q[1] -= 1.25  # our model's rootz has no ref: qpos[1] is the offset from 1.25
        return q

    def normal_reset(self, rng):
        r1, r2 = jax.random.split(rng)
        q = jnp.asarray(self._init_q, jnp.float32) + _uniform(r1, (self.sys.q_size(),), self.reset_noise)
        qd = _uniform(r2, (self.sys.qd_size(),), self.reset_noise)
        return q, qd

    def task_reward(self, ps0, ps, action):
        v = self.forward_velocity(ps0, ps)
        return v + 1.0 - self.ctrl_cost * jnp.sum(action**2), v

    def height(self, ps):
        """Torso height, which gym's observation and OOD rule read as qpos[1]."""
        return ps.x.pos[0, 2]

    def observe(self, ps):
        pos = ps.q.at[1].set(self.height(ps))[1:]
        return jnp.concatenate([pos, jnp.clip(ps.qd, -10, 10)])


class Hopper(_Planar):
    """OOD: the standard rule broken (height <= 0.7, |torso angle| >= 0.2 or |state| >= 100).
    Recovery spawn: lying down, torso at about -100 degrees."""

    xml = "hopper.xml"
    spawn = (-1.273, 0.10, -1.745, 0.0, 0.0, 0.0)

    def is_ood(self, ps):
        z, angle = self.height(ps), ps.q[2]
        state = jnp.concatenate([ps.q[2:], ps.qd])
        healthy = (z > 0.7) & (jnp.abs(angle) < 0.2) & jnp.all(jnp.abs(state) < 100.0)
        return ~healthy


class Walker2d(_Planar):
    """OOD: height outside (0.9, 2.0) or |torso angle| >= 0.3 (SeRO's stricter rule).
    Recovery spawn: lying down, torso at about +90 degrees."""

    xml = "walker2d.xml"
    spawn = (-1.273, 0.10, 1.574, -0.122, 0.0, -0.785, -0.122, 0.0, -0.785)

    def is_ood(self, ps):
        z, angle = self.height(ps), ps.q[2]
        healthy = (z > 0.9) & (z < 2.0) & (jnp.abs(angle) < 0.3)
        return ~healthy


def _set_joint_ranges(spec: mujoco.MjSpec, degrees: dict[str, tuple[float, float]]) -> None:
    """Sets each named hinge's range, given in degrees, whatever unit the file uses."""
    scale = 1.0 if spec.compiler.degree else np.pi / 180.0
    for name, (lo, hi) in degrees.items():
        spec.joint(name).range = [lo * scale, hi * scale]


class AntSero(Ant):
    """Ant on SeRO's model: gymnasium's ant.xml (RK4, dt 0.01 x 5 frames, geom margin 0.01)
    with SeRO's ankle ranges, 0..70 / -70..0 degrees (gymnasium's are 30..70 / -70..-30). Normal
    reset: qpos0 (torso z 0.75, legs flat) + U(-0.1, 0.1) on positions and N(0, 0.1^2) on
    velocities. Recovery spawn: qpos0 rolled 180 degrees about x, torso z 0.25, no noise. The
    OOD rule reads the height from qpos[2] (SeRO's AntNormalEnv and AntOODEnv)."""

    xml = "gymnasium/ant.xml"
    model_name = "sero"
    # MJX's solver at 8 iterations and 8 line-search steps follows native MuJoCo at its defaults
    # (100 and 50) as closely as MJX at those defaults does (tests/test_envs.py); in float32
    # MJX rarely meets the default tolerance, so the defaults run all 100 iterations.
    mjx_opt = {"iterations": 8, "ls_iterations": 8}
    rest_spawn_on_floor = False
    ankle_ranges = {"ankle_1": (0.0, 70.0), "ankle_2": (-70.0, 0.0), "ankle_3": (-70.0, 0.0),
                    "ankle_4": (0.0, 70.0)}

    def edit_model(self, spec):
        _set_joint_ranges(spec, self.ankle_ranges)

    def init_qpos(self):
        return None

    def recovery_qpos(self):
        q = self._init_q.copy()
        q[2] = 0.25
        q[3:7] = [0.0, 1.0, 0.0, 0.0]
        return q

    def height(self, ps):
        return ps.q[2]


def _rootx_velocity(env, ps0, ps):
    """rootx's displacement over the env step / dt: SeRO's forward velocity of the planar tasks
    (RecoveryEnv's torso xpos lags qpos by one substep after mj_step)."""
    return (ps.q[0] - ps0.q[0]) / env.dt


class HalfCheetahSero(HalfCheetah):
    """HalfCheetah on SeRO's model: gymnasium's half_cheetah.xml (Euler, dt 0.01 x 5 frames)
    with SeRO's back thigh, range -0.52..2.094 rad and gear 150 (gymnasium: -0.52..1.05, 120).
    Normal reset: qpos0 + U(-0.1, 0.1), qvel N(0, 0.1^2). Recovery spawn: SeRO's pose exactly
    (rootz -0.5, rooty -165 degrees, back thigh 60 degrees), qvel N(0, 0.1^2)
    (SeRO's HalfCheetahNormalEnv and HalfCheetahOODEnv)."""

    xml = "gymnasium/half_cheetah.xml"
    model_name = "sero"
    # At 4 iterations / 4 line-search steps MJX follows native MuJoCo at its defaults exactly as
    # MJX at the defaults (100 / 50) does, 30 random-action steps from the spawn and from a
    # normal reset; 2 / 4 does not (experiments/results/2026-12-21-sero-models).
    mjx_opt = {"iterations": 4, "ls_iterations": 4}
    rest_spawn_on_floor = False
    bthigh_range = (-0.52, 2.094)  # radians, as the file
    bthigh_gear = 150.0
    spawn = (0.0, -0.5, -2.879790833, 1.047196667, 0.0, 0.0, 0.0, 0.0, 0.0)

    def edit_model(self, spec):
        spec.joint("bthigh").range = list(self.bthigh_range)
        spec.actuator("bthigh").gear[0] = self.bthigh_gear

    def recovery_qpos(self):
        return np.array(self.spawn, np.float64)

    forward_velocity = _rootx_velocity


class _PlanarSero(_Planar):
    """Hopper and Walker2d on gymnasium's v5 files (RK4, dt 0.002 x 4 frames), whose rootz has
    ref 1.25 as gym's: qpos[1] is the torso height, and SeRO's spawn qpos applies as it is.
    Normal reset: qpos0 + U(-5e-3, 5e-3), qvel U(-5e-3, 5e-3); recovery spawn: SeRO's pose
    exactly, at rest."""

    model_name = "sero"
    rest_spawn_on_floor = False

    def height(self, ps):
        return ps.q[1]

    def recovery_qpos(self):
        return np.array(self.spawn, np.float64)

    forward_velocity = _rootx_velocity


class HopperSero(_PlanarSero, Hopper):
    """Hopper on SeRO's model: gymnasium's hopper.xml as it is. SeRO's hopper.xml compiles to
    the same model (body geoms colliding with each other too, condim 1 among them, margin
    0.001); only the foot's body frame sits elsewhere, which moves no joint, geom or inertia."""

    xml = "gymnasium/hopper.xml"
    # As HalfCheetahSero's: 4 / 4 follows native MuJoCo as MJX at the defaults does, 2 / 4 not.
    mjx_opt = {"iterations": 4, "ls_iterations": 4}
    spawn = (-1.27287638, 0.10, -1.745327778, 0.0, 0.0, 0.0)


class Walker2dSero(_PlanarSero, Walker2d):
    """Walker2d on SeRO's model: gymnasium's walker2d.xml with SeRO's thigh ranges, -30..0
    degrees on both legs (gymnasium: -150..0)."""

    xml = "gymnasium/walker2d.xml"
    # 8 / 8 follows native MuJoCo as MJX at the defaults does; 4 / 4 strays from the spawn.
    mjx_opt = {"iterations": 8, "ls_iterations": 8}
    thigh_ranges = {"thigh_joint": (-30.0, 0.0), "thigh_left_joint": (-30.0, 0.0)}
    spawn = (-1.27287638, 0.10, 1.5740085, -0.122172944, 0.0, -0.7853975, -0.122172944, 0.0,
             -0.7853975)

    def edit_model(self, spec):
        _set_joint_ranges(spec, self.thigh_ranges)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class ProbeState:
    """The probe task's physics state: q = (x, theta), qd = their velocities."""

    q: jax.Array
    qd: jax.Array


class Probe(_RecoveryRules):
    """A probe task without MuJoCo, for tests of the trainer (it compiles in seconds): a body
    on a line with a tilt theta in a double well (-k sin 2 theta: upright at 0, flipped at pi,
    stable both). Action 0 pushes it forward while upright (cos theta > 0), action 1 is a
    torque strong enough to cross the well's barrier. Reward = forward velocity + 1 -
    0.5 |a|^2; OOD: cos theta < 0.5; recovery spawn: flipped (theta = pi), at rest."""

    model_name = "point"
    dt = 0.05
    action_size = 2
    well = 2.0  # k: the torque needed to cross the barrier at theta = pi / 2
    torque = 4.0
    push = 4.0
    damping = 1.0
    reset_noise = 0.1

    def __init__(self, phase: str = "train", episode_length: int = EPISODE_LENGTH):
        self._set_phase(phase, episode_length)

    def pipeline_init(self, q, qd) -> ProbeState:
        return ProbeState(jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32))

    def pipeline_step(self, ps: ProbeState, action) -> ProbeState:
        a = jnp.clip(action, -1.0, 1.0)
        upright = jnp.maximum(jnp.cos(ps.q[1]), 0.0)
        acc = jnp.stack([self.push * a[0] * upright,
                         self.torque * a[1] - self.well * jnp.sin(2.0 * ps.q[1])])
        qd = ps.qd + self.dt * (acc - self.damping * ps.qd)
        return ProbeState(ps.q + self.dt * qd, qd)

    def normal_reset(self, rng):
        r1, r2 = jax.random.split(rng)
        return (_uniform(r1, (2,), self.reset_noise),
                self.reset_noise * jax.random.normal(r2, (2,)))

    def recovery_reset(self, rng):
        return jnp.array([0.0, jnp.pi]), jnp.zeros(2)

    def is_ood(self, ps):
        return jnp.cos(ps.q[1]) < 0.5

    def task_reward(self, ps0, ps, action):
        v = (ps.q[0] - ps0.q[0]) / self.dt
        return v + 1.0 - 0.5 * jnp.sum(action**2), v

    def observe(self, ps):
        return jnp.concatenate([jnp.cos(ps.q[1:]), jnp.sin(ps.q[1:]), ps.qd])


# name -> model -> class
_REGISTRY: dict[str, dict[str, Callable[..., RecoveryEnv]]] = {
    "ant": {"sero": AntSero, "brax": Ant},
    "halfcheetah": {"sero": HalfCheetahSero, "brax": HalfCheetah},
    "hopper": {"sero": HopperSero, "brax": Hopper},
    "walker2d": {"sero": Walker2dSero, "brax": Walker2d},
    "probe": {"point": Probe}}


def known_envs() -> tuple[str, ...]:
    """The paper's `TASKS` and every task added with `register`."""
    return tuple(_REGISTRY)


def models(name: str) -> tuple[str, ...]:
    """The models task `name` can be built on (`MODELS` entries or a registered one's)."""
    return tuple(_REGISTRY.get(name, {}))


def default_model(name: str) -> str:
    """The model `make` builds task `name` on when none is given: SeRO's where it has one."""
    have = models(name)
    if not have:
        raise UnknownEnvError(f"unknown env {name!r}; known envs: {', '.join(known_envs())}")
    return "sero" if "sero" in have else have[0]


def register(name: str, env_class: Callable[..., RecoveryEnv], overwrite: bool = False,
             model: str = "sero") -> None:
    """Adds a task on `model`: `env_class(phase=..., episode_length=...)` builds it (a
    `RecoveryEnv` subclass: its model file (`xml`, a path relative to srlar_jax/assets or
    absolute), task reward, observation, OOD predicate and spawn pose). Afterwards
    `make(name)`, `Config(env=name, model=model, ...)` and the trainer accept it."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"an env name must be a non-empty string, got {name!r}")
    if not isinstance(model, str) or not model:
        raise ValueError(f"a model name must be a non-empty string, got {model!r}")
    if model in _REGISTRY.get(name, {}) and not overwrite:
        raise ValueError(f"env {name!r} on model {model!r} is already registered; pass "
                         "overwrite=True to replace it")
    _REGISTRY.setdefault(name, {})[model] = env_class
    make.cache_clear()


@functools.lru_cache(maxsize=None)
def make(name: str, phase: str = "train", episode_length: int = EPISODE_LENGTH,
         model: str | None = None) -> RecoveryEnv:
    """Builds task `name` (one of `known_envs()`) in `phase` ("train" or "recover") on `model`
    (one of `models(name)`; None: `default_model(name)`)."""
    return env_class(name, model)(phase=phase, episode_length=episode_length)


def env_class(name: str, model: str | None = None) -> type:
    """The class `make` builds for task `name` on `model` (None: `default_model(name)`)."""
    if name not in _REGISTRY:
        raise UnknownEnvError(f"unknown env {name!r}; known envs: {', '.join(known_envs())}")
    model = default_model(name) if model is None else model
    if model not in _REGISTRY[name]:
        raise UnknownEnvError(f"env {name!r} has no model {model!r}; its models: "
                              f"{', '.join(models(name))}")
    return _REGISTRY[name][model]


def transition(state: State, action: jax.Array, next_state: State) -> Transition:
    """The transition state --action--> next_state as the buffer stores it (next_state's true
    observation, before any reset; return_to_go left at 0 for a labeller to fill)."""
    return Transition(obs=state.obs, action=action, reward=next_state.reward,
                      next_obs=next_state.obs, termination=next_state.info["termination"],
                      truncation=next_state.info["truncation"], ood=next_state.metrics["ood"],
                      return_to_go=jnp.zeros_like(next_state.reward),
                      uncertainty=jnp.zeros_like(next_state.reward),
                      obs_ood=state.metrics["ood"])


def reset_where_done(done: jax.Array, start: State, state: State) -> State:
    """Batched auto-reset: envs whose `done` is set continue from their `start` state."""
    pick = lambda s, n: jnp.where(done.reshape(done.shape + (1,) * (n.ndim - 1)), s, n)
    return jax.tree.map(pick, start, state)


def rollout(env: RecoveryEnv, act: Callable, key: jax.Array, num_episodes: int, num_steps: int,
            fold: Callable, init: Callable, shard_data: Callable = lambda tree: tree):
    """`num_episodes` episodes of `num_steps` steps from fresh resets under `act(obs, key) ->
    action`, one `lax.scan`: `fold(acc, action, next_state) -> (acc, out)` each step from
    `init(reset_state)`. Returns (reset state, final acc, stacked outs). The keys: resets from
    `split(key, num_episodes)`, actions from `split(fold_in(key, 1), num_steps)`."""
    state = shard_data(jax.vmap(env.reset)(jax.random.split(key, num_episodes)))

    def one(carry, k):
        state, acc = carry
        action = act(state.obs, k)
        nstate = shard_data(jax.vmap(env.step)(state, action))
        acc, out = fold(acc, action, nstate)
        return (nstate, acc), out

    k_act = jax.random.split(jax.random.fold_in(key, 1), num_steps)
    (_, acc), outs = jax.lax.scan(one, (state, init(state)), k_act)
    return state, acc, outs
