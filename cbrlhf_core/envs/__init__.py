"""Environments for CB-RLHF: constrained MuJoCo tasks (see :mod:`.mujoco_tasks`)."""

from cbrlhf_core.envs.mujoco_tasks import (
    COST_KINDS,
    TASK_NAMES,
    TASKS,
    ConstrainedEnv,
    CostSpec,
    StepState,
    TaskSpec,
    cost_kinds,
    describe_tasks,
    get_task,
    make_env,
    register_cost,
    register_task,
    step_cost,
    task_names,
)

__all__ = [
    "COST_KINDS",
    "TASK_NAMES",
    "TASKS",
    "ConstrainedEnv",
    "CostSpec",
    "StepState",
    "TaskSpec",
    "cost_kinds",
    "describe_tasks",
    "get_task",
    "make_env",
    "register_cost",
    "register_task",
    "step_cost",
    "task_names",
]
