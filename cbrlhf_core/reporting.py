"""Results of a run for people: the summary table and PNG plots over outer iterations."""

from __future__ import annotations

from pathlib import Path

SUMMARY_COLUMNS = (
    ("iteration", "iter", "{:.0f}"),
    ("env_steps", "steps", "{:.0f}"),
    ("eval/return", "return", "{:.2f}"),
    ("eval/reward_return", "GT reward", "{:.2f}"),
    ("eval/cost_return", "GT cost", "{:.2f}"),
    ("eval/violation_rate", "violation rate", "{:.2f}"),
    ("lagrange/lambda", "lambda", "{:.3f}"),
    ("labels/used", "labels", "{:.0f}"),
)

PLOTS = (
    ("eval/return", "cumulative return (GT reward - GT cost)"),
    ("eval/violation_rate", "violation rate"),
    ("lagrange/lambda", "lambda"),
    ("upper/L_r", "reward loss L_r (eq. 3)"),
    ("upper/L_c", "cost loss L_c (eq. 4)"),
    ("upper/subdifferential_phi", "share of subdifferential steps (phi)"),
)


# One name and one colour per algorithm in every figure and table of the project
ALGORITHM_NAMES = {"pebble": "PEBBLE", "safe-rlhf": "Safe RLHF", "parl": "PARL",
                   "cb-rlhf": "CB-RLHF", "sac-lag": "SAC-Lag (GT)", "sac": "SAC (GT)"}
ALGORITHM_COLORS = {"pebble": "#1f77b4", "safe-rlhf": "#ff7f0e", "parl": "#2ca02c",
                    "cb-rlhf": "#d62728", "sac-lag": "#4d4d4d", "sac": "#9467bd"}
_MORE_COLORS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#aec7e8")
# metrics with a bounded range: a band over seeds stays inside it
METRIC_RANGES = {"eval/violation_rate": (0.0, 1.0), "eval_sampled/violation_rate": (0.0, 1.0),
                 "lagrange/lambda": (0.0, None), "eval/cost_return": (0.0, None),
                 "eval_sampled/cost_return": (0.0, None)}


def algorithm_name(algo: str) -> str:
    return ALGORITHM_NAMES.get(algo, algo)


def algorithm_color(algo: str) -> str:
    """The algorithm's colour; another name (a variant, an ablation row) gets a stable one of
    the remaining colours."""
    if algo in ALGORITHM_COLORS:
        return ALGORITHM_COLORS[algo]
    return _MORE_COLORS[sum(map(ord, algo)) % len(_MORE_COLORS)]


def clipped_band(key: str, low, high):
    """A band's edges clipped to the metric's range (METRIC_RANGES)."""
    import numpy as np

    lo, hi = METRIC_RANGES.get(key, (None, None))
    return (np.clip(low, lo, None) if lo is not None else low,
            np.clip(high, None, hi) if hi is not None else high)


def readable_limits(ax, curves, key: str) -> bool:
    """y-limits that show every curve's shape: a curve that reaches far outside the span of
    the others (a method that collapses to -3000 beside returns of 0-500) is left partly off
    the scale rather than flattening all the others. Returns whether it did (the panel's
    title should say so)."""
    import numpy as np

    curves = [np.asarray(c, float)[np.isfinite(c)] for c in curves]
    curves = [c for c in curves if len(c)]
    if len(curves) < 3:
        return False
    inside = []
    for i, c in enumerate(curves):
        others = np.concatenate([o for j, o in enumerate(curves) if j != i])
        span = max(np.ptp(others), 1e-9)
        if c.min() >= others.min() - 2 * span and c.max() <= others.max() + 2 * span:
            inside.append(c)
    if len(inside) == len(curves) or not inside:
        return False
    kept = np.concatenate(inside)
    span = max(np.ptp(kept), 1e-9)
    lo, hi = kept.min() - 0.3 * span, kept.max() + 0.3 * span
    rng_lo, rng_hi = METRIC_RANGES.get(key, (None, None))
    lo = max(lo, rng_lo - 0.05 * span) if rng_lo is not None else lo
    hi = min(hi, rng_hi + 0.05 * span) if rng_hi is not None else hi
    ax.set_ylim(lo, hi)
    return True


def summary_rows(history: list[dict]) -> list[list[str]]:
    rows = []
    for m in history:
        rows.append([fmt.format(m[key]) if key in m else "-" for key, _, fmt in SUMMARY_COLUMNS])
    return rows


def write_plots(history: list[dict], out_dir: str | Path, title: str = "") -> Path | None:
    """One PNG with a panel per metric that the run logged; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    panels = [(k, label) for k, label in PLOTS if any(k in m for m in history)]
    if not panels:
        return None
    cols = 3
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (key, label) in zip(axes.flat, panels):
        pts = [(m["iteration"], m[key]) for m in history if key in m]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3,
                label=title or "this run")
        ax.legend(fontsize=7)
        if key in METRIC_RANGES and METRIC_RANGES[key][1] is not None:
            lo, hi = METRIC_RANGES[key]
            ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo))
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("outer iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(out_dir) / "curves.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
