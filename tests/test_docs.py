"""The documentation holds together: every relative link and image path in README.md and
docs/ resolves (a file that exists, and a heading that exists where a link names one), and
docs/README.md, the manual's index, links every page under docs/."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
INDEX = DOCS / "README.md"
PAGES = sorted([ROOT / "README.md", *DOCS.rglob("*.md")])

FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
CODE_SPAN = re.compile(r"(`+)(?!`).+?(?<!`)\1", re.S)
INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.M)
HTML = re.compile(r"<(?:img|a|source)\b[^>]*?\b(?:src|href)\s*=\s*[\"']([^\"']+)[\"']", re.I)
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//)", re.I)


def _prose(text: str) -> str:
    """The text without fenced code blocks and code spans, where brackets are not links."""
    return CODE_SPAN.sub("", FENCE.sub("", text))


def links(text: str) -> list[str]:
    prose = _prose(text)
    return [m.group(1) for pattern in (INLINE, REFERENCE, HTML) for m in pattern.finditer(prose)]


def slug(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading."""
    text = re.sub(r"<[^>]+>", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", page.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def relative_targets(page: Path) -> list[str]:
    return [t for t in links(page.read_text(encoding="utf-8")) if not EXTERNAL.match(t)]


def problem(page: Path, target: str) -> str | None:
    """Why `target`, linked from `page`, does not resolve (None when it does)."""
    path, _, anchor = target.partition("#")
    resolved = page if not path else (page.parent / unquote(path)).resolve()
    if not resolved.exists():
        shown = resolved.relative_to(ROOT) if resolved.is_relative_to(ROOT) else resolved
        return f"{target}: no such file ({shown})"
    if not resolved.is_relative_to(ROOT):
        return f"{target}: outside the repository"
    if anchor and resolved.suffix == ".md" and unquote(anchor).lower() not in anchors(resolved):
        return f"{target}: no heading with the anchor #{anchor} in {resolved.relative_to(ROOT)}"
    return None


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_and_images_resolve(page: Path):
    broken = [p for t in relative_targets(page) if (p := problem(page, t))]
    assert not broken, f"{page.relative_to(ROOT)} has broken links:\n" + "\n".join(broken)


def test_the_index_links_every_page():
    assert INDEX.is_file(), "docs/README.md, the manual's index, is missing"
    linked = {(INDEX.parent / unquote(t.partition("#")[0])).resolve()
              for t in relative_targets(INDEX) if t.partition("#")[0]}
    missing = [str(p.relative_to(ROOT)) for p in PAGES
               if p.is_relative_to(DOCS) and p != INDEX and p.resolve() not in linked]
    assert not missing, "pages docs/README.md does not link: " + ", ".join(missing)


def test_the_checker_finds_links():
    """The patterns above find what they must and skip code."""
    text = ("[a](x.md) ![img](img/p.png) [b](y.md#part \"title\") [ext](https://e.org)\n"
            "`[not](code.md)`\n```\n[not](fenced.md)\n```\n[ref]: z.md\n<img src=\"w.png\">\n")
    assert sorted(links(text)) == ["https://e.org", "img/p.png", "w.png", "x.md", "y.md#part",
                                   "z.md"]
    assert slug("2. Where J_c is measured, and on what scale") == \
        "2-where-j_c-is-measured-and-on-what-scale"


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["cb-rlhf", "pebble", "sac-lag"])
def test_every_metrics_key_of_a_run_is_explained_in_the_tutorial(algorithm):
    from cbrlhf_core.config import build_config
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    cfg = build_config("test", env="Swimmer", algo=algorithm, seed=0)
    trainer = Trainer(cfg, SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed))
    keys = {k for m in trainer.run() for k in m}
    trainer.close()
    import fnmatch

    text = (ROOT / "docs" / "tutorial.md").read_text()
    patterns = [p for p in re.findall(r"`([^`\s]+)`", text) if "*" in p]  # `eval_sampled/*`
    missing = sorted(k for k in keys if f"`{k}`" not in text
                     and not any(fnmatch.fnmatchcase(k, p) for p in patterns))
    assert not missing, f"docs/tutorial.md does not explain {missing}"
