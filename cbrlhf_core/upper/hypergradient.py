"""Hypergradients of CB-RLHF (paper eq. 7-10, Proposition 1; algorithm.md section 4).

This module only assembles: it takes the pieces of the upper level (partial gradients of F) and of
the lower level (second derivatives of the dual G) as flat vectors -- computed exactly by the
tabular CMDP, or estimated from samples for neural r_phi and c_psi -- and returns the update
directions. The same code therefore serves the gradcheck and the MuJoCo trainer, so the gradcheck
tests what training uses. Works with NumPy arrays and torch tensors alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

EXACT = "exact"
SUBDIFFERENTIAL = "subdifferential"


@dataclass
class UpperTerms:
    """Pieces of eq. 7-8 at the current (phi, psi, lambda).

    grad_F_*: partial derivatives of F = -E_D[f] at fixed lambda (direct term plus the score terms
    through pi); grad_F_lambda: dF/dlambda through pi. d2G_*: second derivatives of the dual G.
    nu: the multiplier of lambda >= 0, i.e. dG/dlambda = -J_c(pi) when lambda = 0 (0 otherwise).
    """

    grad_F_phi: Any
    grad_F_psi: Any
    grad_F_lambda: float
    d2G_dlambda2: float
    d2G_dphi_dlambda: Any
    d2G_dpsi_dlambda: Any
    lam: float
    nu: float


@dataclass
class Hypergradient:
    g_phi: Any
    """The direction used for phi: H_phi (exact branch) or the min-norm point of S_phi (eq. 9)."""
    g_psi: Any
    H_phi: Any
    """Eq. 7 at the current point (grad lambda* = 0 on the boundary)."""
    H_psi: Any
    grad_lambda_phi: Any
    grad_lambda_psi: Any
    branch_phi: str
    branch_psi: str
    kappa_phi: float
    """Weight on H in the min-norm combination (1.0 in the exact branch)."""
    kappa_psi: float
    curvature_floored: bool
    """d2G/dlambda2 was below the floor and was clamped before inversion."""
    indirect_clipped: bool = False
    """The path through lambda* was longer than `indirect_ratio_max` times grad F and was
    shortened to it (for phi or psi)."""

    def norms(self) -> dict[str, float]:
        return {
            "g_phi": _norm(self.g_phi),
            "g_psi": _norm(self.g_psi),
            "H_phi": _norm(self.H_phi),
            "H_psi": _norm(self.H_psi),
            "grad_lambda_phi": _norm(self.grad_lambda_phi),
            "grad_lambda_psi": _norm(self.grad_lambda_psi),
        }


def _dot(a: Any, b: Any) -> float:
    return float((a * b).sum())


def _norm(a: Any) -> float:
    return _dot(a, a) ** 0.5


def min_norm_on_segment(h: Any, g: Any) -> tuple[Any, float]:
    """argmin_{kappa in [0,1]} ||kappa h + (1 - kappa) g||: eq. 9-10 with two gradient evaluations."""
    diff = h - g
    denom = _dot(diff, diff)
    if denom == 0.0:
        return h, 1.0
    kappa = min(1.0, max(0.0, -_dot(g, diff) / denom))
    return kappa * h + (1.0 - kappa) * g, kappa


def combine(
    terms: UpperTerms,
    eps: float,
    curvature_floor: float = 0.0,
    lambda_capped: bool = False,
    indirect_ratio_max: float = float("inf"),
) -> Hypergradient:
    """Eq. 7-8 with the Proposition 1 test (Algorithm 1, lines 8-17).

    Interior (lambda > 0): grad lambda* = -(d2G/dlambda2)^-1 d2G/dx dlambda, nu = 0.
    Boundary (lambda = 0): grad lambda* = 0 and grad nu = d2G/dx dlambda.
    Test for x in {phi, psi}: exact iff nu > ||grad_x nu|| eps or lambda > ||grad_x lambda*|| eps.
    Otherwise lambda* has a kink near (phi, psi): the two one-sided hypergradients are H with the
    interior implicit derivative and grad F (lambda* locally constant at 0); take the min-norm
    point of their segment. A lambda held at its cap is locally constant too: H = grad F.

    `indirect_ratio_max` bounds the path through lambda*, grad lambda* * dF/dlambda, to that
    multiple of ||grad F|| (inf: the exact formula, as the gradcheck uses it). With sampled
    pieces it is a ratio of noisy estimates that grows without bound as d2G/dlambda2 -> 0
    (docs/studies/learning.md).
    """
    curvature = terms.d2G_dlambda2
    floored = curvature < curvature_floor
    if floored:
        curvature = curvature_floor
    inv = 1.0 / curvature if curvature > 0 else 0.0

    out: dict[str, Any] = {}
    clipped = False
    for name, grad_F, cross in (
        ("phi", terms.grad_F_phi, terms.d2G_dphi_dlambda),
        ("psi", terms.grad_F_psi, terms.d2G_dpsi_dlambda),
    ):
        grad_lambda_active = -inv * cross  # implicit derivative when the constraint is active
        indirect = grad_lambda_active * terms.grad_F_lambda
        bound = indirect_ratio_max * _norm(grad_F)
        if _norm(indirect) > bound:
            indirect = indirect * (bound / _norm(indirect))
            clipped = True
        H_active = grad_F + indirect
        if lambda_capped:
            grad_lambda, H, branch, g, kappa = 0.0 * cross, grad_F, EXACT, grad_F, 1.0
        elif terms.lam > 0:
            grad_lambda = grad_lambda_active
            exact = terms.lam > _norm(grad_lambda) * eps
            H = H_active
            branch = EXACT if exact else SUBDIFFERENTIAL
        else:
            grad_lambda = 0.0 * cross
            exact = terms.nu > _norm(cross) * eps  # grad nu = d2G/dx dlambda
            H = grad_F
            branch = EXACT if exact else SUBDIFFERENTIAL
        if not lambda_capped:
            if branch == EXACT:
                g, kappa = H, 1.0
            else:
                g, kappa = min_norm_on_segment(H_active, grad_F)
        out[name] = (g, H, grad_lambda, branch, kappa)

    return Hypergradient(
        g_phi=out["phi"][0],
        g_psi=out["psi"][0],
        H_phi=out["phi"][1],
        H_psi=out["psi"][1],
        grad_lambda_phi=out["phi"][2],
        grad_lambda_psi=out["psi"][2],
        branch_phi=out["phi"][3],
        branch_psi=out["psi"][3],
        kappa_phi=out["phi"][4],
        kappa_psi=out["psi"][4],
        curvature_floored=floored,
        indirect_clipped=clipped,
    )
