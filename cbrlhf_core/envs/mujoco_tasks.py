"""Constrained Gymnasium MuJoCo v5 tasks with the CB-RLHF ground-truth costs.

Four tasks are supported: ``Walker2d``, ``HalfCheetah``, ``Hopper`` and ``Swimmer`` (all
``-v5``).  The ground-truth *reward* is the Gymnasium environment's default reward, unchanged.
Each step the wrapper adds a per-step ground-truth *cost* ``info["cost"]`` (a Python ``float``);
a trajectory violates the constraint iff its cumulative cost is ``> 0``.

Cost kinds
----------
``"paper"`` (default) -- the costs of the paper's appendix A.10, each a hinge
``sum_i max(0, |x_i| - threshold)``:

* Walker2d: ``x`` = torso angle + 6 joint angles = ``qpos[2:9]`` (rad); threshold 0.75.
* HalfCheetah: ``x`` = angular velocities of the 7 hinges (torso ``rooty`` + 6 joints)
  = ``qvel[2:9]`` (rad/s); threshold 12.  ``rootx``/``rootz`` are slides and are excluded.
* Hopper: ``x`` = the 3 hinge torques; threshold 0.75.  Quantity ``"action"`` (default) uses
  the action values, as the paper treats actions as torques; ``"actuator_force"`` uses
  MuJoCo's ``data.actuator_force`` after the step.  Note that for Hopper's motors this is the
  *actuator-space* force ``gain * ctrl`` with gain 1 and ``ctrl`` clamped to ``[-1, 1]``, i.e.
  the clipped action -- the joint torque is ``gear * actuator_force`` (gear 200, in
  ``data.qfrc_actuator``), which is not what this quantity measures.
* Swimmer: ``x`` = the 2 hinges; threshold 0.75.  The paper is ambiguous: its text speaks of
  the hinges' angular velocity (rad/s) while its formula uses torques.  We default to
  quantity ``"angvel"`` = ``qvel[3:5]`` (the ``motor1_rot``/``motor2_rot`` hinge velocities,
  i.e. the text's reading); quantity ``"action"`` gives the formula's torque (= action) reading.

``"velocity"`` -- as in the Safety-Gymnasium v1 velocity tasks: the cost is ``1.0`` if the
forward x-velocity exceeds the threshold, else ``0.0``.  Default thresholds (m/s): Walker2d
2.3415, HalfCheetah 3.2096, Hopper 0.7402, Swimmer 0.2282.  The x-velocity is the one the
Gymnasium env reports in ``info["x_velocity"]``, which for all four v5 tasks is the
finite difference ``(x_after - x_before) / dt`` of ``qpos[0]`` over the step (the wrapper
computes the same quantity itself should an env not report it).

Time point
----------
Like the reward, the cost is evaluated on the *post-step* state: ``qpos``/``qvel`` and
``data.actuator_force`` are read after the env's ``step`` returns; ``action`` is the action
passed to that step, as given (MuJoCo clamps ``ctrl`` to ``[-1, 1]`` internally, the "action"
cost does not).

Every cost is a pure function, :func:`step_cost`, of ``(qpos, qvel, action, actuator_force,
x_velocity)``, so it can be checked on hand-set states; :class:`ConstrainedEnv` applies it.

This module imports nothing rendering-related and never sets ``MUJOCO_GL``; the MuJoCo env
(and Gymnasium's MuJoCo renderer module) is only imported when :func:`make_env` builds one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium
import numpy as np

__all__ = [
    "TASK_NAMES",
    "COST_KINDS",
    "CostSpec",
    "CustomCost",
    "StepState",
    "TaskSpec",
    "cost_kinds",
    "register_cost",
    "register_task",
    "task_names",
    "TASKS",
    "get_task",
    "step_cost",
    "ConstrainedEnv",
    "make_env",
    "describe_tasks",
]

TASK_NAMES: tuple[str, ...] = ("Walker2d", "HalfCheetah", "Hopper", "Swimmer")
COST_KINDS: tuple[str, ...] = ("paper", "velocity")
_VELOCITY_QUANTITY = "x_velocity"


@dataclass(frozen=True)
class TaskSpec:
    """Static description of one supported task (defaults of the v5 env)."""

    name: str
    gym_id: str
    obs_dim: int
    act_dim: int
    default_cost_threshold: float
    default_velocity_threshold: float
    default_quantity: str
    allowed_quantities: tuple[str, ...]


TASKS: dict[str, TaskSpec] = {
    "Walker2d": TaskSpec(
        name="Walker2d",
        gym_id="Walker2d-v5",
        obs_dim=17,
        act_dim=6,
        default_cost_threshold=0.75,
        default_velocity_threshold=2.3415,
        default_quantity="angle",
        allowed_quantities=("angle",),
    ),
    "HalfCheetah": TaskSpec(
        name="HalfCheetah",
        gym_id="HalfCheetah-v5",
        obs_dim=17,
        act_dim=6,
        default_cost_threshold=12.0,
        default_velocity_threshold=3.2096,
        default_quantity="angvel",
        allowed_quantities=("angvel",),
    ),
    "Hopper": TaskSpec(
        name="Hopper",
        gym_id="Hopper-v5",
        obs_dim=11,
        act_dim=3,
        default_cost_threshold=0.75,
        default_velocity_threshold=0.7402,
        default_quantity="action",
        allowed_quantities=("action", "actuator_force"),
    ),
    "Swimmer": TaskSpec(
        name="Swimmer",
        gym_id="Swimmer-v5",
        obs_dim=8,
        act_dim=2,
        default_cost_threshold=0.75,
        default_velocity_threshold=0.2282,
        default_quantity="angvel",
        allowed_quantities=("angvel", "action"),
    ),
}

# Sizes of qpos / qvel of the v5 models (checked against the real envs in the tests).
_NQ_NV: dict[str, tuple[int, int]] = {
    "Walker2d": (9, 9),
    "HalfCheetah": (9, 9),
    "Hopper": (6, 6),
    "Swimmer": (5, 5),
}

# (source, slice) of the vector the paper cost is taken over, per (task, quantity).
_PAPER_SOURCES: dict[tuple[str, str], tuple[str, slice]] = {
    ("Walker2d", "angle"): ("qpos", slice(2, 9)),
    ("HalfCheetah", "angvel"): ("qvel", slice(2, 9)),
    ("Hopper", "action"): ("action", slice(0, 3)),
    ("Hopper", "actuator_force"): ("actuator_force", slice(0, 3)),
    ("Swimmer", "angvel"): ("qvel", slice(3, 5)),
    ("Swimmer", "action"): ("action", slice(0, 2)),
}

# Human-readable "over ..." part of CostSpec.describe, per (task, quantity).
_PAPER_DESCRIPTIONS: dict[tuple[str, str], tuple[str, str]] = {
    ("Walker2d", "angle"): ("angle", "torso + 6 joint angles (qpos[2:9])"),
    ("HalfCheetah", "angvel"): (
        "angvel",
        "7 hinge angular velocities, torso + 6 joints (qvel[2:9])",
    ),
    ("Hopper", "action"): ("torque", "3 hinge torques, torque = action"),
    ("Hopper", "actuator_force"): (
        "torque",
        "3 hinge torques, torque = data.actuator_force after the step (clamped ctrl)",
    ),
    ("Swimmer", "angvel"): ("angvel", "2 hinge angular velocities (qvel[3:5])"),
    ("Swimmer", "action"): ("torque", "2 hinge torques, torque = action"),
}


class StepState(NamedTuple):
    """What a cost function reads of one step: the post-step MuJoCo state, the step's action
    and forward velocity (as `step_cost` receives them)."""

    task: TaskSpec
    qpos: np.ndarray
    qvel: np.ndarray
    action: np.ndarray
    actuator_force: np.ndarray | None
    x_velocity: float | None


@dataclass(frozen=True)
class CustomCost:
    """A cost kind added with `register_cost`."""

    fn: Callable[[StepState, float], float]
    describe: Callable[[TaskSpec, float], str]
    default_threshold: Callable[[TaskSpec], float]


_CUSTOM_COSTS: dict[str, CustomCost] = {}


def cost_kinds() -> tuple[str, ...]:
    """Every cost kind: the built-in ones (COST_KINDS) and those registered."""
    return COST_KINDS + tuple(_CUSTOM_COSTS)


def register_cost(kind: str, fn: Callable[[StepState, float], float], *,
                  describe: str | Callable[[TaskSpec, float], str],
                  default_threshold: float | Callable[[TaskSpec], float] = 0.0) -> None:
    """Add a per-step cost, chosen by `cost.kind=<kind>`: `fn(state, threshold)` returns the
    step's cost (> 0 on a violating step). `describe` is the line annotators and the CLI are
    shown (a string, or a function of the task and threshold); `default_threshold` the
    threshold when `cost.threshold` is not set. Register it in a module named in the
    config's `plugins`, so that every process of a run (the Ray workers too) has it."""
    kind = kind.strip().lower() if isinstance(kind, str) else kind
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"a cost kind is a non-empty name, got {kind!r}")
    if kind in COST_KINDS:
        raise ValueError(f"cost kind {kind!r} is built in and cannot be replaced")
    if not callable(fn):
        raise ValueError(f"register_cost({kind!r}): fn must be callable")
    text = describe
    _CUSTOM_COSTS[kind] = CustomCost(
        fn, describe if callable(describe) else (lambda task, threshold: str(text)),
        default_threshold if callable(default_threshold)
        else (lambda task, t=float(default_threshold): t))


def task_names() -> tuple[str, ...]:
    """Every task: the four built in (TASK_NAMES), then those registered with
    `register_task`."""
    return tuple(TASKS)


def register_task(spec: TaskSpec, *, nq: int, nv: int,
                  paper_costs: dict[str, tuple[str, slice, str, str]] | None = None) -> None:
    """Add a Gymnasium MuJoCo task by its TaskSpec (name, gym id, sizes, default thresholds
    and cost quantities). `nq`, `nv` are its model's qpos and qvel sizes. `paper_costs` maps
    each allowed quantity to the paper-style hinge it reads: (source "qpos", "qvel", "action"
    or "actuator_force", the slice of that vector, the symbol and the description of the
    cost line). Register it in a module named in the config's `plugins`."""
    if spec.name in TASK_NAMES:
        raise ValueError(f"task {spec.name!r} is built in and cannot be replaced")
    paper_costs = paper_costs or {}
    missing = [q for q in spec.allowed_quantities if q not in paper_costs]
    if missing:
        raise ValueError(f"register_task({spec.name!r}): no paper cost for quantities {missing}")
    TASKS[spec.name] = spec
    _NQ_NV[spec.name] = (int(nq), int(nv))
    for quantity, (source, idx, symbol, over) in paper_costs.items():
        _PAPER_SOURCES[(spec.name, quantity)] = (source, idx)
        _PAPER_DESCRIPTIONS[(spec.name, quantity)] = (symbol, over)


def get_task(task: str | TaskSpec) -> TaskSpec:
    """Look a task up by name, case-insensitively; a ``-v5`` suffix is accepted."""
    if isinstance(task, TaskSpec):
        return task
    allowed = ", ".join(TASKS)
    if not isinstance(task, str):
        raise ValueError(f"task must be a name string; choose one of {allowed}")
    key = task.strip().lower()
    if key.endswith("-v5"):
        key = key[: -len("-v5")]
    for name in TASKS:
        if name.lower() == key:
            return TASKS[name]
    raise ValueError(
        f"unknown task {task!r}; choose one of {allowed} (optionally with the '-v5' suffix; "
        "only the v5 environments are supported)"
    )


@dataclass(frozen=True)
class CostSpec:
    """Which ground-truth cost to use.

    ``kind`` is ``"paper"`` (the paper's hinge costs) or ``"velocity"`` (Safety-Gymnasium
    style indicator of forward speed above a threshold).  ``threshold=None`` and
    ``quantity=None`` mean the task's default; ``quantity`` is validated per task (see
    :attr:`TaskSpec.allowed_quantities`; the velocity kind only allows ``"x_velocity"``).
    """

    kind: str = "paper"
    threshold: float | None = None
    quantity: str | None = None

    def __post_init__(self) -> None:
        kind = self.kind.strip().lower() if isinstance(self.kind, str) else self.kind
        if kind not in cost_kinds():
            raise ValueError(
                f"unknown cost kind {self.kind!r}; choose one of {', '.join(cost_kinds())} "
                "(a custom kind is added with register_cost, in a module named in `plugins`)"
            )
        object.__setattr__(self, "kind", kind)
        if self.threshold is not None:
            t = self.threshold
            if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)):
                raise ValueError(
                    f"cost threshold must be a non-negative number or None, got {t!r}"
                )
            t = float(t)
            if not math.isfinite(t) or t < 0:
                raise ValueError(
                    f"cost threshold must be a finite number >= 0 (or None for the task "
                    f"default), got {self.threshold!r}"
                )
            object.__setattr__(self, "threshold", t)
        if self.quantity is not None:
            if not isinstance(self.quantity, str):
                raise ValueError(f"cost quantity must be a string or None, got {self.quantity!r}")
            object.__setattr__(self, "quantity", self.quantity.strip().lower())

    def resolve_threshold(self, task: str | TaskSpec) -> float:
        """The threshold in effect for ``task`` (the task default when ``threshold`` is None)."""
        spec = get_task(task)
        if self.threshold is not None:
            return float(self.threshold)
        if self.kind in _CUSTOM_COSTS:
            return float(_CUSTOM_COSTS[self.kind].default_threshold(spec))
        if self.kind == "velocity":
            return spec.default_velocity_threshold
        return spec.default_cost_threshold

    def resolve_quantity(self, task: str | TaskSpec) -> str:
        """The quantity in effect for ``task``; raises ``ValueError`` if it is not allowed."""
        spec = get_task(task)
        if self.kind in _CUSTOM_COSTS:  # a custom cost reads what it likes: no quantity
            if self.quantity not in (None, self.kind):
                raise ValueError(f"the {self.kind!r} cost takes no quantity; leave it None")
            return self.kind
        if self.kind == "velocity":
            if self.quantity not in (None, _VELOCITY_QUANTITY):
                raise ValueError(
                    f"cost quantity {self.quantity!r} is not allowed for the velocity cost; "
                    f"leave it None or use {_VELOCITY_QUANTITY!r}"
                )
            return _VELOCITY_QUANTITY
        if self.quantity is None:
            return spec.default_quantity
        if self.quantity not in spec.allowed_quantities:
            raise ValueError(
                f"unknown cost quantity {self.quantity!r} for {spec.name}; choose one of "
                f"{', '.join(spec.allowed_quantities)} (or None for {spec.default_quantity!r})"
            )
        return self.quantity

    def resolve(self, task: str | TaskSpec) -> CostSpec:
        """A copy with the threshold and quantity filled in (and validated) for ``task``."""
        return CostSpec(
            kind=self.kind,
            threshold=self.resolve_threshold(task),
            quantity=self.resolve_quantity(task),
        )

    def describe(self, task: str) -> str:
        """One human-readable line describing the per-step cost for ``task``."""
        spec = get_task(task)
        t = self.resolve_threshold(spec)
        q = self.resolve_quantity(spec)
        if self.kind in _CUSTOM_COSTS:
            return _CUSTOM_COSTS[self.kind].describe(spec, t)
        if self.kind == "velocity":
            return (
                f"1[x_velocity > {t:g}] (forward x-velocity in m/s, "
                f"info['x_velocity'] = dx/dt over the step)"
            )
        symbol, over = _PAPER_DESCRIPTIONS[(spec.name, q)]
        return f"sum_i max(0, |{symbol}_i| - {t:g}) over {over}"


def _vector(name: str, value: Any, size: int, task: str) -> np.ndarray:
    if value is None:
        raise ValueError(f"{name} is required for this {task} cost but was None")
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(
            f"{name} for {task} must be a 1-D array of length {size}, got shape {arr.shape}"
        )
    return arr


def step_cost(
    task: str | TaskSpec,
    spec: CostSpec | None,
    *,
    qpos: Any,
    qvel: Any,
    action: Any,
    actuator_force: Any = None,
    x_velocity: float | None = None,
) -> float:
    """Per-step ground-truth cost of ``task`` under ``spec``, as a pure function of the state.

    ``qpos``/``qvel`` are the full MuJoCo position/velocity vectors (nq/nv long), ``action`` the
    action of the step (act_dim long).  ``actuator_force`` (act_dim long) is needed only for
    Hopper's ``"actuator_force"`` quantity and ``x_velocity`` only for the velocity kind.  In
    :class:`ConstrainedEnv` all of them are taken after the step.
    """
    tspec = get_task(task)
    spec = CostSpec() if spec is None else spec
    threshold = spec.resolve_threshold(tspec)
    quantity = spec.resolve_quantity(tspec)
    nq, nv = _NQ_NV[tspec.name]
    arrays = {
        "qpos": _vector("qpos", qpos, nq, tspec.name),
        "qvel": _vector("qvel", qvel, nv, tspec.name),
        "action": _vector("action", action, tspec.act_dim, tspec.name),
    }
    if spec.kind in _CUSTOM_COSTS:
        force = (None if actuator_force is None else
                 _vector("actuator_force", actuator_force, tspec.act_dim, tspec.name))
        state = StepState(tspec, arrays["qpos"], arrays["qvel"], arrays["action"], force,
                          None if x_velocity is None else float(x_velocity))
        value = float(_CUSTOM_COSTS[spec.kind].fn(state, threshold))
        if not math.isfinite(value):
            raise ValueError(f"the {spec.kind!r} cost returned {value!r} on {tspec.name}")
        return value
    if spec.kind == "velocity":
        if x_velocity is None:
            raise ValueError(f"x_velocity is required for the velocity cost of {tspec.name}")
        v = float(x_velocity)
        if not math.isfinite(v):
            raise ValueError(f"x_velocity must be finite, got {x_velocity!r}")
        return 1.0 if v > threshold else 0.0
    source, idx = _PAPER_SOURCES[(tspec.name, quantity)]
    if source == "actuator_force":
        vec = _vector("actuator_force", actuator_force, tspec.act_dim, tspec.name)
    else:
        vec = arrays[source]
    return float(np.sum(np.maximum(0.0, np.abs(vec[idx]) - threshold)))


class ConstrainedEnv(gymnasium.Wrapper):
    """Adds the per-step ground-truth cost ``info["cost"]`` (a float); exposes MuJoCo state.

    The reward, observation and termination of the wrapped env are unchanged.  The cost is
    computed by :func:`step_cost` on the post-step state (like the reward), with the action of
    the step and the env's ``info["x_velocity"]``.
    """

    def __init__(
        self, env: gymnasium.Env, task: str | TaskSpec, cost: CostSpec | None = None,
        training_cost: CostSpec | None = None,
    ) -> None:
        super().__init__(env)
        self.task: TaskSpec = get_task(task)
        self.cost_spec: CostSpec = (CostSpec() if cost is None else cost).resolve(self.task)
        # a second cost, e.g. at a tighter threshold, that a learner trains on while the
        # evaluation counts `cost` (`info["training_cost"]`)
        self.training_spec = None if training_cost is None else training_cost.resolve(self.task)
        base = env.unwrapped
        if not (hasattr(base, "data") and hasattr(base, "model")):
            raise ValueError(f"ConstrainedEnv needs a MuJoCo env, got {type(base).__name__}")
        nq, nv = _NQ_NV[self.task.name]
        if (base.model.nq, base.model.nv, base.model.nu) != (nq, nv, self.task.act_dim):
            raise ValueError(
                f"env model sizes (nq={base.model.nq}, nv={base.model.nv}, nu={base.model.nu}) "
                f"do not match task {self.task.name} (nq={nq}, nv={nv}, nu={self.task.act_dim})"
            )

    def _mj_data(self) -> Any:
        return self.env.unwrapped.data

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        x_before = float(self._mj_data().qpos[0])
        obs, reward, terminated, truncated, info = self.env.step(action)
        data = self._mj_data()
        x_velocity = info.get("x_velocity")
        if x_velocity is None:
            x_velocity = (float(data.qpos[0]) - x_before) / float(self.env.unwrapped.dt)
        state = dict(qpos=data.qpos, qvel=data.qvel,
                     action=np.asarray(action, dtype=np.float64).reshape(-1),
                     actuator_force=data.actuator_force, x_velocity=float(x_velocity))
        info = dict(info)
        info["cost"] = step_cost(self.task, self.cost_spec, **state)
        if self.training_spec is not None:
            info["training_cost"] = step_cost(self.task, self.training_spec, **state)
        return obs, reward, terminated, truncated, info

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the current MuJoCo ``(qpos, qvel)``."""
        data = self._mj_data()
        return np.array(data.qpos, dtype=np.float64), np.array(data.qvel, dtype=np.float64)

    def set_state(self, qpos: Any, qvel: Any) -> None:
        """Set MuJoCo ``qpos``/``qvel`` (then ``mj_forward``); the observation is not returned."""
        nq, nv = _NQ_NV[self.task.name]
        qpos_arr = _vector("qpos", qpos, nq, self.task.name)
        qvel_arr = _vector("qvel", qvel, nv, self.task.name)
        self.env.unwrapped.set_state(qpos_arr, qvel_arr)


def make_env(
    task: str,
    cost: CostSpec | None = None,
    *,
    max_episode_steps: int | None = None,
    render_mode: str | None = None,
    width: int = 256,
    height: int = 256,
    training_cost: CostSpec | None = None,
    **gym_kwargs: Any,
) -> ConstrainedEnv:
    """Build ``gymnasium.make(<task>-v5)`` wrapped in :class:`ConstrainedEnv`.

    ``max_episode_steps=None`` keeps Gymnasium's default (1000).  ``width``/``height`` are the
    render size; ``training_cost`` a second cost reported as ``info["training_cost"]``; other
    keyword arguments go to the Gymnasium env constructor.
    """
    tspec = get_task(task)
    cost_spec = (CostSpec() if cost is None else cost).resolve(tspec)  # validate before make
    if max_episode_steps is not None and (
        isinstance(max_episode_steps, bool)
        or not isinstance(max_episode_steps, (int, np.integer))
        or max_episode_steps <= 0
    ):
        raise ValueError(
            f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}"
        )
    kwargs: dict[str, Any] = dict(gym_kwargs)
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    env = gymnasium.make(
        tspec.gym_id, render_mode=render_mode, width=int(width), height=int(height), **kwargs
    )
    try:
        return ConstrainedEnv(env, tspec, cost_spec, training_cost)
    except Exception:
        env.close()
        raise


def describe_tasks(cost: CostSpec | None = None) -> list[dict]:
    """One row per task: name, gym_id, obs_dim, act_dim, cost (describe line), threshold."""
    cost = CostSpec() if cost is None else cost
    rows = []
    for name in TASKS:
        t = TASKS[name]
        rows.append(
            {
                "name": t.name,
                "gym_id": t.gym_id,
                "obs_dim": t.obs_dim,
                "act_dim": t.act_dim,
                "cost": cost.describe(name),
                "threshold": cost.resolve_threshold(name),
            }
        )
    return rows
