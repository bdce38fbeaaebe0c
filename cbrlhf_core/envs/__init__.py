"""Environments for CB-RLHF: constrained MuJoCo tasks (see :mod:`.mujoco_tasks`)."""

from cbrlhf_core.envs.mujoco_tasks import (
    COST_KINDS,
    TASK_NAMES,
    TASKS,
    ConstrainedEnv,
    CostSpec,
    TaskSpec,
    describe_tasks,
    get_task,
    make_env,
    step_cost,
)

__all__ = [
    "COST_KINDS",
    "TASK_NAMES",
    "TASKS",
    "ConstrainedEnv",
    "CostSpec",
    "TaskSpec",
    "describe_tasks",
    "get_task",
    "make_env",
    "step_cost",
]
