"""Replay buffer of the lower level, with the learned reward and cost as relabelled columns.

r_phi and c_psi change at every upper-level update, so stored rewards must not be the values
from collection time. The buffer keeps r_hat and c_hat columns and `relabel()` recomputes all of
them whenever a model changes; new transitions are labelled by the current models when added.
A sampled batch therefore always carries the current models' values -- the same numbers as
recomputing at sampling time, at one batched forward pass per model update instead of one per
SAC step. Storage is torch tensors, so sampling is a few index operations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from cbrlhf_core.data.trajectory import Trajectory
from cbrlhf_core.losses import window_sums


class ConstraintWindows(NamedTuple):
    """The clip-length windows a "clips-worst" J_c_hat is measured on: the worst window of each
    recent episode-run, padded to one length. J_c_hat = sum_r weight_r sum_h gamma^h c(obs, act)
    mask / sum_r weight_r, so its gradient in the cost model's parameters is that of the
    constraint the dual step drives (the max's subgradient: the worst window's)."""

    obs: Tensor  # (runs, length, obs_dim)
    act: Tensor  # (runs, length, act_dim)
    mask: Tensor  # (runs, length): 1 on a window's steps, 0 on the padding
    weight: Tensor  # (runs,): the run's length, as in recent_clip_costs


class SACBatch(NamedTuple):
    obs: Tensor
    act: Tensor
    rew: Tensor
    cost: Tensor
    next_obs: Tensor
    done: Tensor


_FLOAT_FIELDS = ("obs", "act", "next_obs", "done", "r_gt", "c_gt", "r_hat", "c_hat", "qpos", "qvel",
                 "penalty")


class ReplayBuffer:
    """A ring of the last `capacity` transitions, as torch tensors on `device`.

    Args:
        capacity: transitions kept; the oldest is overwritten first.
        obs_dim, act_dim: observation and action sizes.
        nq, nv: sizes of MuJoCo's qpos and qvel, stored so clips can be re-rendered.
        device: where the tensors live.
        seed: of the sampling generator (saved in state_dict for exact resume).

    Columns: obs, act, next_obs, done, the simulator's r_gt and c_gt, the learned r_hat and
    c_hat (relabelled whenever a model changes), the penalty of a step that ended its episode
    for a violation (`lagrange.termination_penalty`), qpos, qvel, (episode, step) to cut clips
    that stay inside one episode, and the policy version that acted (-1: not recorded, as in
    checkpoints written before the column existed).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, nq: int, nv: int,
                 device: torch.device | str = "cpu", seed: int = 0):
        self.capacity, self.device = capacity, torch.device(device)
        shapes = {"obs": obs_dim, "act": act_dim, "next_obs": obs_dim, "qpos": nq, "qvel": nv}
        self.data: dict[str, Tensor] = {}
        for name in _FLOAT_FIELDS:
            dim = shapes.get(name)
            shape = (capacity,) if dim is None else (capacity, dim)
            self.data[name] = torch.zeros(shape, dtype=torch.float32, device=self.device)
        self.data["episode"] = torch.zeros(capacity, dtype=torch.int64, device=self.device)
        self.data["step"] = torch.zeros(capacity, dtype=torch.int64, device=self.device)
        self.data["policy_version"] = torch.full((capacity,), -1, dtype=torch.int64,
                                                 device=self.device)
        self.pos, self.size = 0, 0
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, **values) -> None:
        i = self.pos
        for name, value in values.items():
            self.data[name][i] = torch.as_tensor(value, dtype=self.data[name].dtype)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> SACBatch:
        idx = torch.randint(0, self.size, (batch_size,), generator=self.generator,
                            device=self.device)
        d = self.data
        # the reward SAC optimises: the (learned) reward less a termination penalty, kept in a
        # column of its own so that relabelling r_hat keeps it
        return SACBatch(d["obs"][idx], d["act"][idx], d["r_hat"][idx] - d["penalty"][idx],
                        d["c_hat"][idx], d["next_obs"][idx], d["done"][idx])

    @torch.no_grad()
    def obs_stats(self) -> tuple[Tensor, Tensor]:
        """Mean and standard deviation of the stored observations."""
        obs = self.data["obs"][: self.size]
        return obs.mean(0), obs.std(0, unbiased=False)

    def sample_obs(self, n: int) -> Tensor:
        idx = torch.randint(0, self.size, (n,), generator=self.generator, device=self.device)
        return self.data["obs"][idx]

    @torch.no_grad()
    def relabel(self, fn: Callable[[Tensor, Tensor], Tensor], column: str,
                chunk: int = 16384) -> None:
        """Recompute `column` ("r_hat" or "c_hat") with fn(obs, act) for every stored step."""
        for start in range(0, self.size, chunk):
            end = min(start + chunk, self.size)
            self.data[column][start:end] = fn(self.data["obs"][start:end],
                                              self.data["act"][start:end])

    def _recent_runs(self, steps: int) -> tuple[Tensor, list[int]]:
        """The storage indices of the last `steps` transitions, oldest first, and the edges
        of their runs of consecutive steps of one episode (a run ends where the episode or
        the step count breaks)."""
        n = min(steps, self.size)
        idx = (torch.arange(self.pos - n, self.pos, device=self.device) % self.capacity)
        episode, step = self.data["episode"][idx], self.data["step"][idx]
        breaks = torch.nonzero((episode[1:] != episode[:-1]) | (step[1:] != step[:-1] + 1))
        return idx, [0, *(breaks.squeeze(-1) + 1).tolist(), n]

    @torch.no_grad()
    def recent_clip_costs(self, steps: int, length: int, gamma: float,
                          column: str = "c_hat") -> tuple[Tensor, Tensor, Tensor]:
        """The discounted `column` sums of every `length`-step window of the last `steps` stored
        transitions (windows never cross an episode boundary), the clips the z-labels calibrate
        (algorithm.md section 3: "J_c(clip) > 0" means "the clip violates").

        Returns (worst, mean, steps): per episode-run present in the recent steps, the largest
        window sum, the mean window sum and the run's length (to weight a run cut short by the
        window's start). A run shorter than `length` is one window of its own length. Empty
        tensors when the buffer is empty."""
        if min(steps, self.size) == 0:
            empty = torch.zeros(0, device=self.device)
            return empty, empty, empty
        idx, edges = self._recent_runs(steps)
        values = self.data[column][idx]
        worst, mean = [], []
        for a, b in zip(edges[:-1], edges[1:]):
            sums = window_sums(values[a:b], length, gamma)
            worst.append(sums.max())
            mean.append(sums.mean())
        runs = torch.tensor(edges, dtype=values.dtype, device=self.device)
        return torch.stack(worst), torch.stack(mean), runs[1:] - runs[:-1]

    def worst_windows(self, steps: int, length: int, gamma: float,
                      column: str = "c_hat") -> ConstraintWindows | None:
        """The worst `length`-step window by `column` of each episode-run in the last `steps`
        transitions (the windows behind recent_clip_costs' `worst`), with their steps, to
        differentiate J_c_hat in the cost model. None when the buffer is empty."""
        n = min(steps, self.size)
        if n == 0:
            return None
        idx, edges = self._recent_runs(steps)
        values = self.data[column][idx]
        starts, sizes = [], []
        for a, b in zip(edges[:-1], edges[1:]):
            start = int(window_sums(values[a:b], length, gamma).argmax())
            starts.append(a + start)
            sizes.append(min(length, b - a))
        width = max(sizes)
        offsets = torch.arange(width, device=self.device)
        pos = torch.tensor(starts, device=self.device)[:, None] + offsets  # (runs, width)
        sizes_t = torch.tensor(sizes, device=self.device)
        mask = (offsets[None, :] < sizes_t[:, None]).to(values.dtype)
        rows = idx[pos.clamp(max=n - 1)]
        lengths = torch.tensor([b - a for a, b in zip(edges[:-1], edges[1:])],
                               dtype=values.dtype, device=self.device)
        return ConstraintWindows(self.data["obs"][rows], self.data["act"][rows], mask, lengths)

    def segments(self, n: int, length: int, rng: np.random.Generator,
                 env: str) -> list[Trajectory]:
        """n clips of up to `length` consecutive steps of one stored episode (PEBBLE's and Safe
        RLHF's queries). A step is drawn uniformly and its clip placed inside its episode; an
        episode shorter than `length` (Hopper and Walker2d fall early in training) gives a
        shorter clip, which the loss masks, rather than no clip at all. Each clip carries the
        policy version that generated it."""
        if self.size == 0:
            raise ValueError("the replay buffer is empty; there is nothing to make clips of")
        d = {k: v[: self.size].cpu().numpy() for k, v in self.data.items()}
        # runs of consecutive steps of one episode, in storage order (the ring's wrap breaks one)
        breaks = np.flatnonzero((d["episode"][1:] != d["episode"][:-1])
                                | (d["step"][1:] != d["step"][:-1] + 1)) + 1
        run_start = np.concatenate([[0], breaks])
        run_end = np.concatenate([breaks, [self.size]])  # exclusive
        out: list[Trajectory] = []
        for _ in range(n):
            k = int(np.searchsorted(run_start, int(rng.integers(0, self.size)), side="right")) - 1
            s, e = int(run_start[k]), int(run_end[k])
            i = int(rng.integers(s, e - length + 1)) if e - s > length else s
            j = min(i + length, e)  # exclusive
            sl = slice(i, j)
            tail = j if j < e else j - 1  # the state after the clip's last step, if stored
            out.append(Trajectory(
                env=env, obs=d["obs"][sl], actions=d["act"][sl], rewards=d["r_gt"][sl],
                costs=d["c_gt"][sl],
                qpos=np.concatenate([d["qpos"][sl], d["qpos"][tail:tail + 1]]),
                qvel=np.concatenate([d["qvel"][sl], d["qvel"][tail:tail + 1]]),
                seed=int(d["episode"][i]), policy_version=int(d["policy_version"][i]),
                start_step=int(d["step"][i]), meta={"source": "replay"}))
        return out

    def state_dict(self) -> dict:
        return {"data": {k: v[: self.size].cpu().clone() for k, v in self.data.items()},
                "pos": self.pos, "size": self.size, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        pos, size = state["pos"], state["size"]
        if size > self.capacity:
            raise ValueError(f"the saved buffer holds {size} transitions, more than this "
                             f"one's capacity {self.capacity}")
        # a full ring loaded into a larger one (a run extended on resume): oldest first, and
        # the next transition goes after the newest instead of over the oldest
        unroll = size < self.capacity and pos != size
        for k, v in state["data"].items():
            self.data[k][:size] = (v.roll(-pos, 0) if unroll else v).to(self.device)
        self.pos, self.size = (size, size) if unroll else (pos, size)
        self.generator.set_state(state["generator"])
