import json
import subprocess
import sys

import pytest

from nlcap.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "nlcap", *args], capture_output=True,
                          text=True, timeout=300)


def test_info_json(sim_dataset, capsys):
    assert main(["info", str(sim_dataset), "--json", "--verify"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info) >= {"scenes", "agents", "dt", "n_past", "n_future", "lanes", "sources",
                         "fingerprint"}
    assert info["scenes"] == 60 and info["verified"] is True


@pytest.mark.parametrize("args, code, msg", [
    (["simulate", "--scenes", "0", "--out", "x"], 2, "expected a positive integer"),
    (["simulate", "--scenes", "3", "--seed", "-1", "--out", "x"], 2, "expected an integer >= 0"),
    (["simulate", "--scenes", "3", "--out", "x", "--net-kinds", "moon"], 2, "unknown --net-kinds"),
    (["info", "/nonexistent/ds"], 1, "no such dataset directory"),
])
def test_error_paths_have_no_traceback(args, code, msg):
    r = run(*args)
    assert r.returncode == code, r.stderr
    assert msg in r.stderr and "Traceback" not in r.stderr


def test_simulate_refuses_existing_out(tmp_path):
    (tmp_path / "ds").mkdir()
    r = run("simulate", "--scenes", "2", "--out", str(tmp_path / "ds"))
    assert r.returncode == 1 and "already exists" in r.stderr and "Traceback" not in r.stderr


def test_info_on_a_folder_that_is_not_a_dataset(tmp_path):
    r = run("info", str(tmp_path))
    assert r.returncode == 1 and "not an nlcap dataset" in r.stderr


def test_simulate_cli_writes_dataset(tmp_path):
    r = run("simulate", "--scenes", "5", "--seed", "2", "--out", str(tmp_path / "ds"), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["scenes"] == 5 and "trivial_share" in out and "window_kinds" in out


@pytest.mark.slow
def test_demo_runs_every_stage_on_a_tiny_budget(tmp_path):
    """The main job end to end (both vocabularies, the baseline, the table, the samples)."""
    out = tmp_path / "demo"
    # two simulation chunks at seed 10: one trains, one tests (the split keeps chunks whole)
    r = run("demo", "--out", str(out), "--scenes", "240", "--seed", "10", "--epochs", "1",
            "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[9/9" in r.stdout and "BLEU" in r.stdout
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [x["model"] for x in rows] == ["constant_velocity", "lstm", "ours synthetic",
                                          "ours natural"]
    assert "bleu" in rows[3] and "token_recall@6" in rows[2]
    for png in ("scenes.png", "sample_synthetic.png", "sample_natural.png", "sample_edited.png"):
        assert (out / png).stat().st_size > 0, png


def test_demo_refuses_a_split_without_test_scenes(sim_dataset):
    """60 scenes at SUMO seed 3 are two chunks, one in train and one in val: no test scene,
    so the demo stops with the numbers and what to pass instead."""
    from nlcap.cli import CommandError
    from nlcap.commands import _demo_needs_train_and_test
    from nlcap.data import load_scenes

    with pytest.raises(CommandError, match=r"2 simulation chunk\(s\).*train 30 / val 30 / test 0"):
        _demo_needs_train_and_test(load_scenes(sim_dataset), 60, 3)


def test_pretty_evaluate_output_leaves_the_breakdowns_to_json():
    from nlcap.run_cli import _pretty

    out = _pretty({"minFDE@3s": 2.5, "horizon_steps": {"1s": 9, "3s": 29}, "agents": 3,
                   "per_token_minFDE@3s": {"Stop": {"mean": 1.0, "count": 2}}})
    assert "minFDE@3s                2.5000" in out and "{'1s': 9, '3s': 29}" in out
    assert "Stop" not in out and out.endswith("(with --json also: per_token_minFDE@3s)")


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "inf", "two"])
def test_evaluate_refuses_a_bad_miss_threshold_before_any_work(sim_dataset, bad, capsys):
    with pytest.raises(SystemExit) as e:  # argparse: before the dataset or a model is read
        main(["evaluate", "cv", "--data", str(sim_dataset), "--miss-threshold", bad])
    assert e.value.code == 2 and "--miss-threshold" in capsys.readouterr().err


def test_evaluate_reports_the_miss_rate(sim_dataset, capsys):
    assert main(["evaluate", "cv", "--data", str(sim_dataset), "--split", "all", "--json",
                 "--miss-threshold", "0.5"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["miss_threshold_m"] == 0.5 and 0.0 <= res["MR@1s"] <= res["MR@3s"] <= 1.0
