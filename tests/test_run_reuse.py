"""One config, one run: a finished run that another benchmark made with exactly a cell's
settings stands for that cell (a sweep's `reuse:`, bench/runs.py's `reuse`), linked in rather
than run again; a run with other settings, or unfinished, never does."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from cbrlhf.sweep import SweepError, cell_name, link_run, load_sweep, reusable_run
from cbrlhf_core.config import build_config, config_text

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import runs  # noqa: E402  bench/runs.py

PRESET = "test"


def _finished_run(folder: Path, env: str, algorithm: str, seed: int,
                  overrides: list[str] = (), iterations: int | None = None) -> Path:
    cfg = build_config(PRESET, env, algorithm, seed, overrides=list(overrides))
    path = folder / cfg.run_name
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(config_text(cfg))
    done = cfg.iterations if iterations is None else iterations
    (path / "metrics.jsonl").write_text("".join(
        json.dumps({"iteration": k, "eval/return": float(k)}) + "\n" for k in range(1, done + 1)))
    return path


def test_only_a_finished_run_with_the_cells_settings_is_reused(tmp_path):
    cell = build_config(PRESET, "Swimmer", "cb-rlhf", 0)
    other, half, same = tmp_path / "other", tmp_path / "half", tmp_path / "same"
    _finished_run(other, "Swimmer", "cb-rlhf", 0, ["lagrange.kind=dual-ascent"])
    _finished_run(half, "Swimmer", "cb-rlhf", 0, iterations=cell.iterations - 1)
    assert reusable_run(cell, [other, half]) is None
    source = _finished_run(same, "Swimmer", "cb-rlhf", 0)
    # the first folder that holds this very run wins; the others are passed over
    assert reusable_run(cell, [other, half, same]) == source
    assert reusable_run(build_config(PRESET, "Swimmer", "cb-rlhf", 1), [same]) is None
    # a config this code cannot read is not the cell's run
    (source / "config.yaml").write_text("sac: [1, 2\n")
    assert reusable_run(cell, [same]) is None


@pytest.mark.parametrize("algorithm, overrides, reads_the_path", [
    ("cb-rlhf", [], True),
    ("cb-rlhf", ["upper.bilevel=false"], False),
    ("safe-rlhf", [], False), ("parl", [], False), ("pebble", [], False),
    ("sac-lag", [], False)])
def test_the_lambda_paths_settings_decide_reuse_only_where_a_step_reads_them(
        tmp_path, algorithm, overrides, reads_the_path):
    # what a new default of the bound changes (bench/bilevel.py); the runs' metrics are
    # identical where it is unread (tests/core/test_upper_switches.py)
    source = _finished_run(tmp_path, "Swimmer", algorithm, 0, overrides)
    for changed in (["upper.indirect_ratio_max=10"], ["upper.lambda_path=false"]):
        cell = build_config(PRESET, "Swimmer", algorithm, 0, overrides=overrides + changed)
        assert (reusable_run(cell, [tmp_path]) is None) == reads_the_path
    if algorithm == "cb-rlhf" and not overrides:  # the path off: its bound is unread
        made = build_config(PRESET, "Swimmer", algorithm, 0, overrides=["upper.lambda_path=false"])
        (source / "config.yaml").write_text(config_text(made))
        bound = ["upper.lambda_path=false", "upper.indirect_ratio_max=10"]
        assert reusable_run(build_config(PRESET, "Swimmer", algorithm, 0, overrides=bound),
                            [tmp_path]) == source
        assert reusable_run(build_config(PRESET, "Swimmer", algorithm, 0), [tmp_path]) is None
        (source / "config.yaml").write_text(config_text(build_config(PRESET, "Swimmer",
                                                                     algorithm, 0)))
    # every other setting still decides
    cell = build_config(PRESET, "Swimmer", algorithm, 0, overrides=overrides + ["sac.lr=7e-4"])
    assert reusable_run(cell, [tmp_path]) is None
    assert reusable_run(build_config(PRESET, "Swimmer", algorithm, 0, overrides=overrides),
                        [tmp_path]) == source


def test_a_benchmark_links_the_run_instead_of_training_it_again(tmp_path):
    source = _finished_run(tmp_path / "lower-level" / "default", "Swimmer", "safe-rlhf", 2)
    before = (source / "metrics.jsonl").read_bytes()
    path = tmp_path / "bilevel" / "safe-rlhf" / source.name
    line = runs.train(path, PRESET, "Swimmer", "safe-rlhf", 2, [],
                      reuse=(tmp_path / "lower-level" / "default",))
    assert "reused" in line
    assert path.is_symlink() and path.resolve() == source.resolve()
    assert not Path(path.readlink()).is_absolute()  # the repository can move
    assert runs.finished(path, PRESET, "Swimmer", "safe-rlhf", [])  # read like its own run
    assert (source / "metrics.jsonl").read_bytes() == before
    assert runs.train(path, PRESET, "Swimmer", "safe-rlhf", 2, []).endswith("finished before")
    # a folder of its own is never replaced by a link
    own = tmp_path / "own" / source.name
    own.mkdir(parents=True)
    assert not link_run(own, source) and not own.is_symlink()


def test_a_link_made_through_a_linked_folder_reads_the_same_from_the_real_checkout(tmp_path):
    # a frozen tree's results folders are links into the checkout; the sweep's `reuse:`
    # folders are resolved, its output folder is not
    checkout, frozen = tmp_path / "main" / "results", tmp_path / "frozen" / "results"
    source = _finished_run(checkout / "lower-level", "Swimmer", "safe-rlhf", 2)
    (checkout / "table1").mkdir()
    frozen.mkdir(parents=True)
    (frozen / "table1").symlink_to(checkout / "table1", target_is_directory=True)
    assert link_run(frozen / "table1" / source.name, source.resolve())
    link = checkout / "table1" / source.name
    assert link.readlink() == Path("../lower-level") / source.name
    moved = tmp_path / "clone"  # another checkout's name: the link still finds its run
    checkout.parent.rename(moved)
    assert (moved / "results" / "table1" / source.name / "metrics.jsonl").is_file()


def test_a_sweep_files_reuse_folders_are_relative_to_the_file(tmp_path):
    (tmp_path / "configs").mkdir()
    (tmp_path / "runs" / "a").mkdir(parents=True)
    spec = tmp_path / "configs" / "grid.yaml"
    grid = "preset: test\nalgorithms: [pebble]\nenvs: [Swimmer]\nseeds: [0]\n"
    spec.write_text(grid + "reuse: [../runs/a, ../runs/not-yet]\n")
    sweep = load_sweep(spec)
    assert sweep.reuse == [tmp_path / "runs" / "a", tmp_path / "runs" / "not-yet"]
    assert sweep.missing_reuse() == [tmp_path / "runs" / "not-yet"]  # the CLI warns of it
    (tmp_path / "runs" / "file").write_text("")
    for reuse, words in (("../runs/file", "is not a folder"), ("a-folder", "must be a list")):
        spec.write_text(grid + f"reuse: {'[' + reuse + ']' if '/' in reuse else reuse}\n")
        with pytest.raises(SweepError, match=words):
            load_sweep(spec)


def test_a_variant_is_a_row_of_its_own_with_its_settings_and_its_name(tmp_path):
    spec = tmp_path / "grid.yaml"
    grid = "preset: test\nalgorithms: [cb-rlhf]\nenvs: [Swimmer]\nseeds: [0]\n" \
           "overrides: [eval.episodes=2]\n"
    spec.write_text(grid + "variants:\n  cb-rlhf-bilevel-off: {algorithm: cb-rlhf, "
                    "overrides: [upper.bilevel=false]}\n")
    sweep = load_sweep(spec)
    assert sweep.rows == ["cb-rlhf", "cb-rlhf-bilevel-off"]
    (row, plain), (variant, off) = sweep.cells()
    assert (row, variant) == ("cb-rlhf", "cb-rlhf-bilevel-off")
    assert plain.upper.bilevel and not off.upper.bilevel  # its own setting, on top of the file's
    assert off.algorithm == "cb-rlhf" and off.eval.episodes == plain.eval.episodes == 2
    assert cell_name(variant, off) == "Swimmer-cb-rlhf-bilevel-off-s0"
    # a run of the variant's settings made elsewhere under the algorithm's name (the bi-level
    # benchmark's layout) stands for the variant's cell, not for the algorithm's
    folder = tmp_path / "bilevel" / "cb-rlhf-bilevel-off"
    made = _finished_run(folder, "Swimmer", "cb-rlhf", 0,
                         ["eval.episodes=2", "upper.bilevel=false"])
    assert reusable_run(off, [folder], cell_name(variant, off)) == made
    assert reusable_run(plain, [folder], cell_name(row, plain)) is None
    for text, words in (("  pebble: {algorithm: cb-rlhf}\n", "a name of its own"),
                        ("  x: {algorithm: ppo}\n", "algorithm must be one of"),
                        ("  x: {algorithm: cb-rlhf, overrides: upper.bilevel=false}\n",
                         "overrides must be a list"),
                        ("  x: {algorithm: cb-rlhf, seeds: [1]}\n", "algorithm: and overrides:")):
        spec.write_text(grid + "variants:\n" + text)
        with pytest.raises(SweepError, match=words):
            load_sweep(spec)


def test_a_page_made_again_keeps_its_superseded_note(tmp_path):
    doc = tmp_path / "old.md"
    note = ["> **Superseded by [the new page](new.md)** for every number it shares.",
            "> Read the new page for results."]
    doc.write_text("\n".join(["# Old results", "", *note, "", "| a | b |", ""]))
    runs.write_report(doc, "# Old results\n\nRemade from the runs.\n")
    assert doc.read_text() == "\n".join(["# Old results", "", *note, "", "Remade from the runs.\n"])
    # a current page stays as written, and a note already in the new text is not doubled
    runs.write_report(doc, "# Old results\n\n" + note[0] + "\n\nx\n")
    assert doc.read_text().count(runs.SUPERSEDED) == 1
    fresh = tmp_path / "fresh.md"
    runs.write_report(fresh, "# New\n\ny\n")
    assert fresh.read_text() == "# New\n\ny\n"
