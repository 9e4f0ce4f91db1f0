"""experiments/vmap_study.py --quick: a vmapped study against separate runs, every figure measured."""

import importlib.util
import json
import math
import os

import pytest

_PATH = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", "vmap_study.py")


def load_script(monkeypatch):
    """The script as a module; monkeypatch undoes its AMPO_JAX_CACHE_DIR default at teardown (jax is
    imported already, so in this process the setting changes nothing; a later child would inherit it)."""
    monkeypatch.delenv("AMPO_JAX_CACHE_DIR", raising=False)
    spec = importlib.util.spec_from_file_location("vmap_study", _PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_study_of_n_values_takes_n_distinct_grid_values_with_both_ends(monkeypatch):
    script = load_script(monkeypatch)
    assert script.indices(1, 8) == [0]
    assert script.indices(2, 8) == [0, 7]
    assert script.indices(4, 8) == [0, 2, 5, 7]
    for n in range(2, 9):
        picked = script.indices(n, 8)
        assert len(picked) == n and picked[0] == 0 and picked[-1] == 7


@pytest.mark.slow  # 75-160 s on 2 cores: it compiles 4 programs with the compilation cache off
def test_quick_study_reports_positive_compiles_and_finite_per_value_costs(monkeypatch, tmp_path):
    script = load_script(monkeypatch)
    out = tmp_path / "vmap.json"
    # SAC keeps the four compiles (2 studies, 2 separate runs) short: the script is the same for any algorithm
    res = script.main(["--quick", "--env", "inverted_pendulum", "--algo", "sac", "--out", str(out)], log=lambda _: None)
    saved = json.loads(out.read_text())
    assert saved["rows"] == json.loads(json.dumps(res["rows"]))
    assert [r["n"] for r in saved["rows"]] == [1, 2]
    assert saved["grid"] == ["0.0001", "0.001"]
    assert saved["config"]["algo"] == "sac" and saved["config"]["env"] == "inverted_pendulum"
    assert saved["epochs"] == 2 and saved["key"] == "sac.lr"
    assert set(saved["runs"]["separate"]) == {"0.0001", "0.001"}
    for key in ("load_before", "load_after", "jax", "device", "machine", "wall_s"):
        assert saved[key]
    for row in saved["rows"]:
        for name in ("vmapped_compile_s", "vmapped_evaluate_compile_s", "separate_compile_s", "vmapped_epoch_s",
                     "separate_epoch_s", "vmapped_explore_s", "vmapped_whole_s", "separate_whole_s"):
            assert row[name] > 0, name
        for name in ("per_value_epoch_s", "compile_saved_s", "compile_ratio", "epoch_ratio", "whole_ratio"):
            assert math.isfinite(row[name]), name
        assert math.isclose(row["per_value_epoch_s"] * row["n"], row["vmapped_epoch_s"])
    two = saved["rows"][1]
    runs = saved["runs"]
    assert math.isclose(two["separate_compile_s"], sum(r["compile_s"] for r in runs["separate"].values()))
    # every member trained: one finite evaluation return per value
    assert len(runs["vmapped"]["2"]["final_eval_return"]) == 2
    assert all(math.isfinite(x) for x in runs["vmapped"]["2"]["final_eval_return"])
