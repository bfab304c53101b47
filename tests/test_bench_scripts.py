"""The training-step bench scripts run, report what they say they report, and refuse bad
input (their timings are not checked: benchmarks, not tests)."""

from __future__ import annotations

import json
import shutil

import pytest

from conftest import load_bench


def test_lstm_calls_times_both_kernels(capsys):
    mod = load_bench("lstm_calls")
    assert mod.main(["--steps", "1", "3", "--rows", "5", "--reps", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"fused_1x5", "cell_1x5", "fused_3x5", "cell_3x5"}
    assert all(v > 0 for v in out.values())
    with pytest.raises(SystemExit):
        mod.main(["--steps", "0"])
    assert "at least 1" in capsys.readouterr().err


def test_real_batch_step_reports_slots_and_suffixes(sim_dataset, tmp_path, capsys):
    from nlcap.cli import main as nlcap

    mod = load_bench("real_batch_step")
    ds = tmp_path / "ds"
    shutil.copytree(sim_dataset, ds)
    with pytest.raises(SystemExit):  # not a dataset
        mod.main(["--data", str(tmp_path / "missing")])
    assert "not an nlcap dataset" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        mod.main(["--data", str(ds), "--scenes", "0"])
    assert "--scenes must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # not annotated yet: refused, with the command to run
        mod.main(["--data", str(ds), "--batches", "1", "--scenes", "4"])
    assert "nlcap annotate" in capsys.readouterr().err
    assert nlcap(["annotate", str(ds)]) == 0
    with pytest.raises(SystemExit):  # more scenes than the dataset has
        mod.main(["--data", str(ds), "--batches", "100", "--scenes", "32"])
    assert "need 3200" in capsys.readouterr().err
    assert mod.main(["--data", str(ds), "--batches", "2", "--scenes", "4", "--reps", "1",
                     "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    from nlcap.data import SceneDataset, select_agents

    scenes = SceneDataset(ds).scenes(range(8))
    assert out["real"]["agents"] == sum(len(select_agents(s, 4)) for s in scenes)
    assert out["real"]["agents_per_slot"] == round(out["real"]["agents"] / 32, 3)
    assert out["bench"]["agents_per_slot"] == 1.0 and out["bench"]["agents"] == 32
    for r in out.values():
        assert r["agents_per_s"] > 0 and 0.0 <= r["suffix_padding"] < 1.0


def test_split_leak_counts_the_old_rule_and_none_by_chunk(sim_dataset, capsys):
    mod = load_bench("split_leak")
    assert mod.main(["--data", str(sim_dataset), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["window"]["leaked"] > 0 and out["group"]["leaked"] == 0
    for r in out.values():
        assert r["train"] + r["val"] + r["test"] == 60
        assert r["leaked_focal"] <= r["leaked"] <= r["test"]


def test_filters_reads_the_first_scenes_of_a_dataset_with_settings(sim_dataset, capsys):
    """``bench/filters.py --data DIR --scenes N`` scores the first N scenes; ``--config``
    changes labeller settings, and a wrong one is refused by name."""
    mod = load_bench("filters")
    outs = []
    for cfg in ("{}", '{"use_lanes": false}'):
        assert mod.main(["--data", str(sim_dataset), "--scenes", "25", "--json",
                         "--config", cfg]) == 0
        outs.append(json.loads(capsys.readouterr().out))
    assert outs[0]["info"]["scenes"] == outs[1]["info"]["scenes"] == 25
    assert outs[0]["info"]["agents_without_map"] == 0
    assert outs[1]["info"]["agents_without_map"] == outs[1]["info"]["agents_evaluated"] > 0
    with pytest.raises(ValueError, match="use_lanes must be true or false"):
        mod.main(["--data", str(sim_dataset), "--json", "--config", '{"use_lanes": "no"}'])


def test_speed_model_ddp_bench_runs_two_ranks():
    """The DDP training figure starts two ranks through the trainer's own set-up and reads
    rank 0's timing (it broke once when ``nlcap.train._dist`` gained a third value)."""
    mod = load_bench("speed_model")
    per_s, per_cpu_s = mod.train_ddp(1, 1, world=2, trainer_defaults=True)
    assert per_s > 0 and per_cpu_s > 0
