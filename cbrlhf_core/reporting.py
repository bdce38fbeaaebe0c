"""Results of a run for people: the summary table and PNG plots over outer iterations."""

from __future__ import annotations

from pathlib import Path

SUMMARY_COLUMNS = (
    ("iteration", "iter", "{:.0f}"),
    ("env_steps", "env steps", "{:.0f}"),
    ("eval/return", "return", "{:.2f}"),
    ("eval/violation_rate", "violation rate", "{:.2f}"),
    ("lagrange/lambda", "lambda", "{:.3f}"),
    ("labels/used", "labels used", "{:.0f}"),
)

PLOTS = (
    ("eval/return", "cumulative return (GT reward - GT cost)"),
    ("eval/violation_rate", "violation rate"),
    ("lagrange/lambda", "lambda"),
    ("upper/L_r", "reward loss L_r (eq. 3)"),
    ("upper/L_c", "cost loss L_c (eq. 4)"),
    ("upper/subdifferential_phi", "share of subdifferential steps (phi)"),
)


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
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3)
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
