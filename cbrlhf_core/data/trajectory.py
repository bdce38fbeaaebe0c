"""Trajectories (clips): what a labeller sees and what the upper level learns from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """One clip of the constrained task.

    obs[t], actions[t]: the state an action was taken in and the action; rewards[t], costs[t]:
    ground truth for that step (seen only by the oracle and evaluation). qpos/qvel[t] hold the
    MuJoCo state before step t and one more entry after the last step, so a clip can be rendered
    later from stored states without re-simulating.
    """

    env: str
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    seed: int
    policy_version: int
    start_step: int = 0
    terminated: bool = False
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def reward_return(self) -> float:
        return float(self.rewards.sum())

    @property
    def cost_return(self) -> float:
        return float(self.costs.sum())

    @property
    def violates(self) -> bool:
        """The paper's rule: a trajectory violates the constraint iff its cumulative cost > 0."""
        return self.cost_return > 0.0

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"obs": self.obs, "actions": self.actions, "rewards": self.rewards,
                "costs": self.costs, "qpos": self.qpos, "qvel": self.qvel}

    def header(self) -> dict:
        return {"env": self.env, "seed": self.seed, "policy_version": self.policy_version,
                "start_step": self.start_step, "terminated": self.terminated,
                "length": len(self), "meta": self.meta}

    @classmethod
    def from_parts(cls, header: dict, arrays: dict[str, np.ndarray]) -> Trajectory:
        return cls(env=header["env"], seed=header["seed"], policy_version=header["policy_version"],
                   start_step=header.get("start_step", 0),
                   terminated=header.get("terminated", False), meta=header.get("meta", {}),
                   **{k: np.asarray(arrays[k]) for k in
                      ("obs", "actions", "rewards", "costs", "qpos", "qvel")})


@dataclass
class TrajectoryPair:
    """A query: two clips of the same length budget, compared by a labeller."""

    tau0: Trajectory
    tau1: Trajectory
    iteration: int
    pair_key: str
