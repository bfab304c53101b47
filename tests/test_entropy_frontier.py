"""bench/entropy_frontier.py: the matched comparisons on known curves, and one real sweep
on a tiny trained pair."""

from __future__ import annotations

import json

import pytest

from conftest import load_bench


def _bench():
    return load_bench("entropy_frontier")


def _row(run, s, fde, ent, joint=None):
    return {"run": run, "noise_scale": s, "minFDE@3s": fde, "entropy": ent,
            "entropy_joint": ent if joint is None else joint}


def test_matched_interpolates_between_the_scales_that_bracket():
    b = _bench()
    rows = [_row("g:ours", 0.0, 3.0, -2.0, -1.0), _row("g:ours", 1.0, 2.0, -1.0, 0.0),
            _row("g:ours", 0.5, 2.5, -1.5, -0.5),
            _row("g:lstm", 1.0, 2.8, -1.25, -0.75), _row("g:lstm", 0.0, 4.0, -2.0),
            _row("g:mha", 1.0, 1.0, 5.0)]
    m = {x["baseline"]: x for x in b.matched(rows, "g:ours", ["g:lstm", "g:mha"])}
    lstm = m["g:lstm"]
    assert lstm["baseline_minFDE@3s"] == 2.8  # the baseline as trained (scale 1)
    assert lstm["language_minFDE@3s_at_baseline_entropy"] == pytest.approx(2.25)
    assert lstm["language_minFDE@3s_at_baseline_entropy_joint"] == pytest.approx(2.75)
    assert lstm["language_entropy_at_baseline_minFDE@3s"] == pytest.approx(-1.8)
    # the curves compared at equal entropy over the range both reach (-2 to -1.25 nats):
    # lstm 4.0 -> 2.8 m, ours 3.0 -> 2.25 m, so the gap runs from 1.0 down to 0.55 m
    g = lstm["minFDE@3s_gap_over_shared_entropy"]
    assert g["entropy_range"] == [-2.0, -1.25]
    assert g["min"] == pytest.approx(0.55) and g["max"] == pytest.approx(1.0)
    assert m["g:mha"]["minFDE@3s_gap_over_shared_entropy"] is None  # no overlap
    # beyond the sweep: said, not extrapolated
    assert m["g:mha"]["language_minFDE@3s_at_baseline_entropy"] is None
    assert m["g:mha"]["language_entropy_at_baseline_minFDE@3s"] is None


def test_a_sweep_on_a_tiny_pair(tmp_path, capsys):
    from conftest import make_scene

    from nlcap.data import write_scenes
    from nlcap.train import TrainConfig, train

    ds = tmp_path / "ds"
    write_scenes([make_scene(i, n_agents=2 + i % 3, n_past=8, n_future=12) for i in range(32)],
                 ds)
    for dec in ("ours", "lstm"):
        train(TrainConfig(data=str(ds), out=str(tmp_path / dec), epochs=1, batch_size=8,
                          seed=3, progress=False, decoder=dec))
    b = _bench()
    assert b.main(["--data", str(ds), "--group", "s3", f"ours={tmp_path / 'ours'}",
                   f"lstm={tmp_path / 'lstm'}", "--scales", "0,1", "--split", "all", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    rows = {(r["run"], r["noise_scale"]): r for r in res["rows"]}
    assert set(rows) == {(f"s3:{m}", s) for m in ("ours", "lstm") for s in (0.0, 1.0)}
    # no noise: the plain decoder's N samples coincide (the KDE's floor); more noise, more
    # spread
    assert rows[("s3:lstm", 0.0)]["entropy"] < rows[("s3:lstm", 1.0)]["entropy"]
    assert rows[("s3:ours", 0.0)]["entropy"] < rows[("s3:ours", 1.0)]["entropy"]
    assert res["matched"]["s3"][0]["baseline"] == "s3:lstm"
    # the tables again from the saved output, without evaluating
    saved = tmp_path / "frontier.json"
    saved.write_text(json.dumps(res))
    assert b.main(["--from-json", str(saved), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["matched"] == res["matched"] and again["rows"] == res["rows"]
    with pytest.raises(SystemExit):
        b.main(["--data", str(ds), "--group", "s3", f"ours={tmp_path / 'ours'}",
                f"lstm={tmp_path / 'lstm'}", "--scales", "0,0.5"])  # no scale 1
    assert "--scales must include 1" in capsys.readouterr().err
