"""`train`, `run` (embedded) and a one-run sweep log identical metrics for one config and seed
(tests/repro_paths.py, which a reviewer can also run by hand)."""

import pytest

from tests.repro_paths import differences, refusals, run_paths


@pytest.mark.slow
@pytest.mark.ray
def test_train_run_and_sweep_log_identical_metrics(tmp_path):
    results = run_paths(tmp_path, "test", "Swimmer", "cb-rlhf", seed=0)
    assert len(results["train"]) == 3
    assert any(k.startswith("upper/") for k in results["train"][-1])  # the bi-level step ran
    for path in ("run", "sweep"):
        assert differences(results["train"], results[path]) == [], path
    answers = refusals(tmp_path / "train", "test", "Swimmer", "cb-rlhf", seed=0)
    for command in ("train", "run"):
        assert "already holds a run; pass --resume" in answers[f"{command} again"]
        assert "algorithm 'cb-rlhf' (asked 'pebble')" in answers[f"{command} resume as another run"]


def test_differences_names_what_differs():
    ref = [{"iteration": 1, "a": 1.0, "b": float("nan")}]
    assert differences(ref, [{"iteration": 1, "a": 1.0, "b": float("nan")}]) == []
    assert differences(ref, [{"iteration": 1, "a": 1.0000001, "b": float("nan")}]) == [
        "iteration 1: a 1.0000001 != 1.0"]
    assert differences(ref, [{"iteration": 1, "b": 0.0}]) == [
        "iteration 1: a missing", "iteration 1: b 0.0 != nan"]
    assert differences(ref, []) == ["0 iterations, not 1"]
