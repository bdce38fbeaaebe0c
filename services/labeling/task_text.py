"""What an annotator is told about each task, in one line each."""

from __future__ import annotations

from cbrlhf_core.envs.mujoco_tasks import CostSpec

# What an annotator is told about each task: the goal and the constraint, in one line.
TASK_LINES = {
    "Walker2d": ("walk forward (to the right) fast without falling",
                 "keep the torso and joint angles small (no extreme bends)"),
    "HalfCheetah": ("run forward (to the right) fast",
                    "keep the joints from swinging too fast"),
    "Hopper": ("hop forward (to the right) fast without falling",
               "use little joint torque (no violent kicks)"),
    "Swimmer": ("swim forward (to the right) fast",
                "keep the joints from turning too fast"),
}


def describe(env: str, config: dict) -> str:
    goal, constraint = TASK_LINES[env]
    section = config.get("cost") if isinstance(config, dict) else None
    try:  # (the schema refuses a cost that is not an object; a stored row may predate that)
        cost = CostSpec(**{k: v for k, v in (section if isinstance(section, dict) else {}).items()
                           if k in ("kind", "threshold", "quantity")})
        detail = cost.describe(env)
    except (TypeError, ValueError, KeyError):
        detail = ""
    line = f"{env}: the robot should {goal}. Constraint: {constraint}."
    return f"{line} (cost: {detail})" if detail else line
