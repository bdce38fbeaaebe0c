"""How lambda follows the constraint: the lower level's dual strategies (`lagrange.kind`).

Each takes the dual step's measure of the constraint, the per-step cost J_c_hat (the clips'
discounted cost over their discount mass, or the cost critic's value: LagrangeConfig.estimator),
and returns the new lambda in [0, lambda_max]. The constraint is J_c <= -margin: a margin > 0
trains against a tighter threshold than the evaluation's, so that the policy keeps a buffer from
the boundary, where a hinge cost is tiny but still counts as a violation.

- `DualAscent`: Algorithm 1's projected step lambda <- clip(lambda + omega * e, 0, lambda_max),
  e = J_c_hat + margin (dG/dlambda = -J_c by Danskin). As control it is pure integral action,
  which overshoots and oscillates;
- `PIDLagrangian` (Stooke, Achiam and Abbeel 2020, "Responsive safety in RL by PID Lagrangian
  methods"): lambda = clip(K_P e + I + K_D (J - J_prev)_+, 0, lambda_max) with the integral
  I <- clip(I + K_I e, 0, lambda_max); the proportional term answers a violation at once and
  the derivative term before the cost has peaked, which the integral alone does too late.
"""

from __future__ import annotations

from cbrlhf_core.config import LagrangeConfig


class DualAscent:
    def __init__(self, cfg: LagrangeConfig):
        self.cfg = cfg

    def step(self, lam: float, j_c: float) -> float:
        return lam + self.cfg.lr * (j_c + self.cfg.margin)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class PIDLagrangian:
    def __init__(self, cfg: LagrangeConfig):
        self.cfg = cfg
        self.integral = float(cfg.init)  # lambda starts at `init` with no error yet
        self.previous: float | None = None  # the last J_c_hat, for the derivative
        self.smoothed: float | None = None

    def step(self, lam: float, j_c: float) -> float:
        c = self.cfg
        # the P and D terms read an exponential average of J_c_hat: one window of clips is a
        # noisy measure, and the D term differences two of them
        self.smoothed = j_c if self.smoothed is None else (
            c.pid_smoothing * self.smoothed + (1 - c.pid_smoothing) * j_c)
        error = self.smoothed + c.margin
        self.integral = min(max(0.0, self.integral + c.pid_ki * (j_c + c.margin)), c.lambda_max)
        rise = 0.0 if self.previous is None else max(0.0, self.smoothed - self.previous)
        self.previous = self.smoothed
        return c.pid_kp * error + self.integral + c.pid_kd * rise

    def state_dict(self) -> dict:
        return {"integral": self.integral, "previous": self.previous, "smoothed": self.smoothed}

    def load_state_dict(self, state: dict) -> None:
        self.integral, self.previous = state["integral"], state["previous"]
        self.smoothed = state["smoothed"]


# early termination keeps dual ascent's lambda; what it adds is in the rollout (the episode
# ends at its first violating step) and in the reward (the termination penalty)
DUAL_STRATEGIES = {"dual-ascent": DualAscent, "pid": PIDLagrangian,
                   "early-termination": DualAscent}


def make_dual(cfg: LagrangeConfig) -> DualAscent | PIDLagrangian:
    return DUAL_STRATEGIES[cfg.kind](cfg)
