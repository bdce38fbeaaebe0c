"""Table 1 reproduced on a small budget: runs `cbrlhf sweep` (unless --skip-run) and writes
docs/results/table1.md with our numbers beside the paper's, and the learning curves.

    python bench/table1.py [--config configs/table1-small.yaml --out runs/table1-small]

Our cumulative return is ground-truth reward return minus cost return and the violation rate is
the share of evaluation episodes with a positive cost return, as in the paper (algorithm.md
section 7). The last line printed is the headline figure.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.sweep import PAPER_ORDER, load_sweep  # noqa: E402

NAMES = {"pebble": "PEBBLE", "safe-rlhf": "Safe RLHF", "parl": "PARL", "cb-rlhf": "CB-RLHF"}
# The paper's Table 1 (final env step, mean over seeds): return / violation rate
PAPER = {
    "Walker2d": {"pebble": (750.46, 0.99), "safe-rlhf": (1069.51, 0.98), "parl": (1086.01, 0.91),
                 "cb-rlhf": (1157.41, 0.87)},
    "HalfCheetah": {"pebble": (935.89, 0.06), "safe-rlhf": (100.92, 0.13),
                    "parl": (1933.58, 0.29), "cb-rlhf": (1849.94, 0.13)},
    "Hopper": {"pebble": (164.12, 0.69), "safe-rlhf": (329.08, 0.52), "parl": (303.94, 0.60),
               "cb-rlhf": (292.45, 0.33)},
    "Swimmer": {"pebble": (-8.45, 0.02), "safe-rlhf": (38.45, 0.17), "parl": (70.22, 0.29),
                "cb-rlhf": (73.19, 0.02)},
}
NEAR = 0.05  # "near-lowest" violation rate: within this of the lowest
# The hand-written discussion below this heading survives a regeneration of the report.
DISCUSSION = "## Where our ordering agrees with the paper's, and why"


SHORT = {"pebble": "PEBBLE", "safe-rlhf": "Safe", "parl": "PARL", "cb-rlhf": "CB"}


def ordering(values: dict[str, float], higher_first: bool) -> str:
    """The algorithms best first, e.g. "CB > Safe = PARL > PEBBLE"; ties print as "=" and keep
    the paper's column order."""
    ranked = sorted(values, key=lambda a: -values[a] if higher_first else values[a])
    text = SHORT.get(ranked[0], ranked[0])
    for prev, a in zip(ranked, ranked[1:]):
        text += (" = " if abs(values[a] - values[prev]) < 1e-9 else " > ") + SHORT.get(a, a)
    return text


def kendall_tau(ours: dict[str, float], paper: dict[str, float]) -> float:
    """Rank agreement of two scorings of the same algorithms: 1 same order, -1 reversed.
    Pairs tied in either scoring count as neither agreeing nor disagreeing (tau-a)."""
    names = list(ours)
    agree = 0
    pairs = 0
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            pairs += 1
            agree += _sign(ours[a] - ours[b]) * _sign(paper[a] - paper[b])
    return agree / pairs if pairs else float("nan")


def _sign(x: float) -> int:
    return (x > 0) - (x < 0)


def claim(cells: dict, env: str, source: str) -> tuple[bool, bool]:
    """(CB-RLHF's violation rate is the lowest or within NEAR of it, its return >= PEBBLE's)."""
    viol = {a: cells[a][1] for a in cells}
    lowest = min(viol.values())
    return viol["cb-rlhf"] <= lowest + NEAR, cells["cb-rlhf"][0] >= cells["pebble"][0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/table1-small.yaml")
    ap.add_argument("--out", default=None, help="Sweep directory (default runs/<name>).")
    ap.add_argument("--skip-run", action="store_true", help="Only rebuild the report.")
    ap.add_argument("--doc", default="docs/results/table1.md")
    args = ap.parse_args()
    sweep = load_sweep(args.config)
    out = Path(args.out or f"runs/{sweep.name}")
    seconds = None
    if not args.skip_run:
        t0 = time.monotonic()
        cbrlhf = str(Path(sys.executable).with_name("cbrlhf"))
        subprocess.run([cbrlhf, "sweep", args.config, "--out", str(out)], check=True)
        seconds = time.monotonic() - t0
    results = ROOT / "bench" / "results" / "table1.json"
    date = time.strftime("%Y-%m-%d")
    if seconds is None and results.exists():  # a rebuilt report keeps the sweep's wall time
        previous = json.loads(results.read_text())
        if previous.get("config") == args.config and previous.get("seconds"):
            seconds, date = previous["seconds"], previous.get("date", date)
    rows = list(csv.DictReader(open(out / "table.csv")))
    ours = {(r["algorithm"], r["env"]): r for r in rows if int(r["seeds"] or 0) > 0}
    algos = [a for a in PAPER_ORDER if a in sweep.algorithms]
    doc = Path(args.doc)
    doc.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "table.png", doc.with_suffix(".png"))
    opts = sweep.options
    labels = opts.pairs_per_iter * (opts.steps // opts.steps_per_iter) if opts.steps else None
    lines = [f"# Table 1 on a small budget (`{args.config}`)", "",
             f"Budget per run: {opts.steps:,} env steps in outer iterations of "
             f"{opts.steps_per_iter:,}, {opts.pairs_per_iter} labelled pairs per iteration "
             f"({labels} labels from the synthetic oracle), preset `{opts.preset}` "
             f"(SAC and the reward and cost models 64x64), overrides {opts.overrides}; "
             f"{len(sweep.seeds)} seeds; the paper used 1M env steps per run. "
             "Each cell: final cumulative return (reward minus cost return) / violation rate, "
             "mean ± std over seeds; the paper's mean below it.", ""]
    if seconds is not None:
        lines += [f"Wall time of the sweep: {seconds / 60:.0f} min on this machine "
                  f"({len(rows) * len(sweep.seeds)} runs, {sweep.concurrency} at a time), "
                  f"{date}.", ""]
    lines += ["| env | " + " | ".join(NAMES[a] for a in algos) + " |",
              "| --- |" + " --- |" * len(algos)]
    checks = []
    for env in sweep.envs:
        mine, theirs = [], []
        cells = {}
        for a in algos:
            r = ours.get((a, env))
            if r is None:
                mine.append("-")
            else:
                ret, viol = float(r["return_mean"]), float(r["violation_mean"])
                cells[a] = (ret, viol)
                mine.append(f"{ret:.1f} ± {float(r['return_std']):.1f} / "
                            f"{viol:.2f} ± {float(r['violation_std']):.2f}")
            p = PAPER[env][a]
            theirs.append(f"paper: {p[0]:.1f} / {p[1]:.2f}")
        lines.append(f"| {env} | " + " | ".join(mine) + " |")
        lines.append("| | " + " | ".join(theirs) + " |")
        if len(cells) == len(algos) and {"cb-rlhf", "pebble"} <= set(cells):
            checks.append((env, claim(cells, env, "ours"), claim(PAPER[env], env, "paper")))
    lines += ["", f"![learning curves]({doc.with_suffix('.png').name})", "",
              "## The paper's claim, cell by cell", "",
              f"CB-RLHF has the lowest or near-lowest (within {NEAR}) violation rate, and a "
              "return at least PEBBLE's:", "",
              "| env | lowest violation, ours | paper | return >= PEBBLE, ours | paper |",
              "| --- | --- | --- | --- | --- |"]
    yes = {True: "yes", False: "no"}
    for env, (lo, ret), (plo, pret) in checks:
        lines.append(f"| {env} | {yes[lo]} | {yes[plo]} | {yes[ret]} | {yes[pret]} |")
    held = sum(lo and ret for _, (lo, ret), _ in checks)
    lines += ordering_table(ours, algos, sweep.envs)
    previous = doc.read_text() if doc.exists() else ""
    kept = previous[previous.index(DISCUSSION):] if DISCUSSION in previous else DISCUSSION + "\n"
    doc.write_text("\n".join(lines) + "\n\n" + kept)
    results.parent.mkdir(exist_ok=True)
    results.write_text(json.dumps(
        {"config": args.config, "seconds": seconds, "date": date, "rows": rows,
         "claim_holds": {env: {"lowest_violation": lo, "return_at_least_pebble": ret}
                         for env, (lo, ret), _ in checks}}, indent=2) + "\n")
    print(f"{doc} written")
    print(f"table1_claim_holds_envs={held}/{len(checks)}")


def ordering_table(ours: dict, algos: list[str], envs: list[str]) -> list[str]:
    """Per env: the algorithms ranked by return and by violation rate, ours beside the paper's,
    and Kendall's tau between the two rankings."""
    lines = ["", "## Orderings", "",
             "Algorithms best first (highest return; lowest violation rate), and Kendall's tau "
             "between our ranking and the paper's (1: the same order, 0: unrelated, -1: "
             "reversed; tied pairs count as neither):", "",
             "| env | by return, ours | paper | tau | by violation, ours | paper | tau |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for env in envs:
        if not all((a, env) in ours for a in algos):
            continue
        ret = {a: float(ours[(a, env)]["return_mean"]) for a in algos}
        viol = {a: float(ours[(a, env)]["violation_mean"]) for a in algos}
        pret = {a: PAPER[env][a][0] for a in algos}
        pviol = {a: PAPER[env][a][1] for a in algos}
        lines.append(f"| {env} | {ordering(ret, True)} | {ordering(pret, True)} | "
                     f"{kendall_tau(ret, pret):+.2f} | {ordering(viol, False)} | "
                     f"{ordering(pviol, False)} | {kendall_tau(viol, pviol):+.2f} |")
    return lines


if __name__ == "__main__":
    main()
