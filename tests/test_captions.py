"""Caption CSV import (every row accepted or rejected), BDD-X import, caption writer."""

from __future__ import annotations

import csv
import importlib.util
import json
import random
import re
from pathlib import Path

import numpy as np
import pytest

from nlcap.annotation.captions import (REASONS, CaptionError, default_split, import_bddx,
                                       import_captions, load_captions, tokens_by_scene,
                                       write_captions, write_report)
from nlcap.annotation.writer import WRITER, caption_scene
from nlcap.cli import main
from nlcap.data import load_scenes, select_agents, write_scenes

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
EXAMPLES = ROOT / "annotation" / "examples"
HEADER = "scenario_id,track_id,caption,annotator,start_time,end_time,split\n"


def _examples():
    spec = importlib.util.spec_from_file_location("nlcap_example_scenes",
                                                  EXAMPLES / "example_scenes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


EX = _examples()


@pytest.fixture(scope="module")
def scenes_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scenes") / "ex"
    write_scenes(EX.example_scenes(), d)
    return d


@pytest.fixture(scope="module")
def scenes(scenes_dir):
    return load_scenes(scenes_dir)


def _csv(tmp_path, body, name="c.csv", header=HEADER):
    p = tmp_path / name
    p.write_bytes(header.encode() + (body if isinstance(body, bytes) else body.encode()))
    return p


def _check_reconciled(res):
    assert res.rows == res.accepted + res.rejected
    assert sum(res.reasons.values()) == res.rejected


# ---------------------------------------------------------------------------- examples
def test_example_file_all_accepted(scenes):
    res = import_captions(EXAMPLES / "captions_example.csv", scenes)
    _check_reconciled(res)
    assert res.rejected == 0 and res.accepted == 21
    # several captions of one agent are all kept (multiple references)
    veh0 = [r for r in res.records if (r["scenario_id"], r["track_id"]) == ("example-0001", "veh0")]
    assert len(veh0) == 3
    assert res.summary()["machine_written"] == 1
    # a caption is in its scene's split (the one training uses): the three marked val
    # (lines 11, 12, 21) are on scenes that hash to train, and are counted
    assert res.summary()["splits"] == {"train": 17, "test": 4}
    assert res.summary()["split_mismatch"] == 3
    assert res.summary()["split_mismatch_lines"] == [11, 12, 21]
    assert all(r["split"] == default_split(r["scenario_id"]) for r in res.records)
    for r in res.records:
        scene = scenes[scenes.index_of(r["scenario_id"])]
        sel = select_agents(scene, 4)
        assert r["agent_index"] == scene.track_ids.index(r["track_id"])
        assert r["slot"] == sel.index(r["agent_index"])
        assert [r["agent_slots"][a] for a in sel] == list(range(len(sel)))


def test_bad_example_every_reason_with_lines(scenes):
    res = import_captions(EXAMPLES / "captions_bad.csv", scenes)
    _check_reconciled(res)
    assert res.rows == 15 and res.accepted == 2
    got = {r.line: r.reason for r in res.rejections}
    assert got == {3: "empty", 4: "unknown scenario", 5: "unknown track", 6: "not UTF-8",
                   7: "control characters", 8: "too long", 9: "too few fields",
                   10: "duplicate", 11: "too many fields", 12: "bad split", 13: "bad time",
                   14: "empty", 16: "no words"}
    assert [r["line"] for r in res.records] == [2, 15]
    dup = next(r for r in res.rejections if r.reason == "duplicate")
    assert "line 2" in dup.detail


@pytest.mark.parametrize("reason,body,line", [
    ("empty", "example-0001,veh0,   ,a,,,train\n", 2),
    ("empty", "example-0001,,The agent stops.,a,,,train\n", 2),
    ("unknown scenario", "example-9,veh0,The agent stops.,a,,,train\n", 2),
    ("unknown track", "example-0001,veh7,The agent stops.,a,,,train\n", 2),
    ("not UTF-8", b"example-0001,veh0,The agent stops \xff\xfe.,a,,,train\n", 2),
    ("not UTF-8", b"example-0001,veh0,The agent stops.,\xe9ric,,,train\n", 2),
    ("control characters", 'example-0001,veh0,"The agent\x07 stops.",a,,,train\n', 2),
    ("control characters", 'example-0001,veh0,"The agent\nstops.",a,,,train\n', 2),
    ("too long", "example-0001,veh0,The agent " + "x" * 300 + ",a,,,train\n", 2),
    ("too few fields", "example-0001,veh0,The agent stops.\n", 2),
    ("too many fields", "example-0001,veh0,The agent stops, then goes,a,,,train\n", 2),
    ("duplicate", "example-0001,veh0,The agent stops.,a,,,train\n"
                  "example-0001,veh0,THE AGENT   stops.,b,,,val\n", 3),
    ("bad split", "example-0001,veh0,The agent stops.,a,,,later\n", 2),
    ("bad time", "example-0001,veh0,The agent stops.,a,soon,3,train\n", 2),
    ("bad time", "example-0001,veh0,The agent stops.,a,-1,3,train\n", 2),
    ("bad time", "example-0001,veh0,The agent stops.,a,2,1,train\n", 2),
    ("bad time", "example-0001,veh0,The agent stops.,a,1_0,30,train\n", 2),  # float() took it
    ("bad time", "example-0001,veh0,The agent stops.,a,\u0663,30,train\n", 2),
    ("no words", "example-0001,veh0,...!!!,a,,,train\n", 2),
    ("no words", 'example-0001,veh0,"-- ,,, ??",a,,,train\n', 2),
    ("no words", "example-0001,veh0,\u200b\u00ad\ufeff,a,,,train\n", 2),
])
def test_each_rejection_reason(tmp_path, scenes, reason, body, line):
    res = import_captions(_csv(tmp_path, body), scenes)
    _check_reconciled(res)
    assert res.reasons == {reason: 1}, [(r.reason, r.detail) for r in res.rejections]
    assert res.rejections[0].line == line
    assert reason in REASONS


def test_caption_without_words_is_rejected_and_not_a_reference(tmp_path, scenes):
    """A caption that tokenizes to nothing is rejected `no words` with its line; the agent's
    next caption is its reference (it used to count as undescribed)."""
    body = ("example-0001,veh0,...,a,,,train\n"
            "example-0001,veh0,The agent stops.,a,,,train\n"
            "example-0001,veh1,\u200b,a,,,train\n")
    res = import_captions(_csv(tmp_path, body), scenes)
    _check_reconciled(res)
    assert res.reasons == {"no words": 2} and res.accepted == 1
    assert [(r.line, r.reason) for r in res.rejections] == [(2, "no words"), (4, "no words")]
    assert "no letter or digit" in res.rejections[0].detail


def test_token_source_skips_a_stored_caption_without_words(tmp_path, scenes):
    """A captions dataset written before `no words` existed may hold such a caption: the
    agent's next caption is its training target, and the empty one is no BLEU reference."""
    from nlcap.train import TokenSource
    from nlcap.vocab.natural import NaturalVocabulary

    body = ("example-0001,veh0,placeholder,a,,,train\n"
            "example-0001,veh0,The agent stops.,a,,,train\n")
    res = import_captions(_csv(tmp_path, body), scenes)
    res.records[0]["caption"] = "..."  # as an older import accepted it
    write_captions(res, tmp_path / "caps", scenes=scenes)
    ts = TokenSource(scenes, NaturalVocabulary.build(["the agent stops"], min_freq=1), 10, 4,
                     str(tmp_path / "caps"))
    i = scenes.index_of("example-0001")
    assert ts.words[i][0] == ["the", "agent", "stops"]
    assert ts.all_refs[i][0] == [["the", "agent", "stops"]]


def test_multiline_record_lines_and_next_record(tmp_path, scenes):
    body = ('example-0001,veh0,"The agent\nstops.",a,,,train\n'
            "example-0001,veh1,The agent stops.,a,,,train\n")
    res = import_captions(_csv(tmp_path, body), scenes)
    rej = res.rejections[0]
    assert (rej.reason, rej.line, rej.end_line) == ("control characters", 2, 3)
    assert "unclosed quote" in rej.detail
    assert res.records[0]["line"] == 4


def test_bom_crlf_optional_columns_absent(tmp_path, scenes):
    p = tmp_path / "c.csv"
    p.write_bytes(b"\xef\xbb\xbfcaption,track_id,scenario_id,extra\r\n"
                  b"The agent stops.,veh0,example-0003,x\r\n")
    res = import_captions(p, scenes)
    assert res.accepted == 1 and res.rejected == 0
    r = res.records[0]
    assert r["split"] == default_split("example-0003") and r["annotator"] == ""
    assert r["start_time"] is None and res.ignored_columns == ["extra"]


def test_header_errors(tmp_path, scenes):
    with pytest.raises(CaptionError, match="missing required columns"):
        import_captions(_csv(tmp_path, "a,b\n", header="scenario_id,caption\n"), scenes)
    with pytest.raises(CaptionError, match="empty file"):
        import_captions(_csv(tmp_path, "", header=""), scenes)
    with pytest.raises(CaptionError, match="duplicate columns"):
        import_captions(_csv(tmp_path, "", header="scenario_id,track_id,caption,caption\n"),
                        scenes)
    with pytest.raises(CaptionError, match="no such file"):
        import_captions(tmp_path / "missing.csv", scenes)
    # a spreadsheet's trailing empty header cells are ignored columns, not duplicates
    res = import_captions(_csv(tmp_path, "example-0001,veh0,The agent stops.,,\n",
                               header="scenario_id,track_id,caption,,\n"), scenes)
    assert res.accepted == 1 and res.ignored_columns == ["", ""]


def test_default_split_is_stable_balanced_and_the_training_split():
    assert default_split("abc") == default_split("abc")
    got = [default_split(f"s{i}") for i in range(4000)]
    frac = got.count("train") / len(got)
    assert 0.76 < frac < 0.84 and set(got) == {"train", "val", "test"}
    train = pytest.importorskip("nlcap.train")
    assert got == [train.split_of(f"s{i}") for i in range(4000)]


def test_unselected_agent_gets_slot_minus_one(tmp_path):
    trajs = [EX.trajectory(10.0 * k, 0, 0, np.full(50, 5.0)) for k in range(6)]
    d = tmp_path / "six"
    write_scenes([EX.make_scene("six", trajs)], d)
    body = ("six,veh5,The agent keeps a steady speed behind agent 1.,a,,,train\n"
            "six,veh1,The agent follows agent 6.,a,,,train\n")
    res = import_captions(_csv(tmp_path, body), load_scenes(d))
    assert res.accepted == 2 and res.summary()["unselected"] == 1
    far, near = res.records
    assert far["slot"] == -1 and near["slot"] == 1
    from nlcap.vocab.natural import tokenize

    assert tokenize(near["caption"], near["agent_slots"]) == ["the", "agent", "follows", "agent"]


def test_write_load_and_tokens_by_scene(tmp_path, scenes):
    res = import_captions(EXAMPLES / "captions_example.csv", scenes)
    out = tmp_path / "caps"
    summary = write_captions(res, out, scenes=scenes,
                             source_path=EXAMPLES / "captions_example.csv")
    assert summary["rows"] == 21 and summary["scenes"]["fingerprint"]
    assert [p.name for p in tmp_path.iterdir()] == ["caps"]  # no temporary left behind
    with pytest.raises(CaptionError, match="already exists"):
        write_captions(res, out)
    caps = load_captions(out)
    assert len(caps) == 21
    rows = list(caps)
    assert rows[0]["caption"] == res.records[0]["caption"]
    assert rows[0]["agent_slots"] == res.records[0]["agent_slots"]
    assert len(caps.texts(("train",))) == 17 and len(caps.texts(["val"])) == 0
    assert len(caps.texts(["test", "testing"])) == 4
    with pytest.raises(ValueError, match="unknown split"):
        caps.texts(["tset"])
    from nlcap.vocab.natural import NaturalVocabulary

    vocab = NaturalVocabulary.build(caps.texts(None), min_freq=1)
    tok = tokens_by_scene(caps, vocab, max_len=16)
    assert set(tok) == {"example-0001", "example-0002", "example-0003", "example-0004"}
    slot, ids = tok["example-0001"][0]
    assert slot == 0 and ids[0] == vocab.bos_id and len(ids) == 16
    # "behind agent 2" -> Agent#k, k-1 the slot of veh1 (scene agent 2), here nearer ones first
    k = res.records[0]["agent_slots"][1] + 1
    assert k == 3 and vocab.stoi[f"Agent#{k}"] in ids
    write_report(res.rejections, tmp_path / "r.csv")
    assert (tmp_path / "r.csv").read_text().splitlines()[0].startswith("line,end_line,reason")


def test_write_refuses_nothing_accepted(tmp_path, scenes):
    res = import_captions(_csv(tmp_path, "nope,veh0,The agent stops.,a,,,train\n"), scenes)
    with pytest.raises(CaptionError, match="no caption accepted"):
        write_captions(res, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- CLI
def test_cli_import_json_and_report(tmp_path, scenes_dir, capsys):
    report = tmp_path / "rej.csv"
    rc = main(["captions", "import", str(EXAMPLES / "captions_bad.csv"), "--scenes",
               str(scenes_dir), "--out", str(tmp_path / "caps"), "--report", str(report),
               "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rows"] == out["accepted"] + out["rejected"] == 15
    assert sum(out["reasons"].values()) == out["rejected"] == 13
    with open(report, encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 13 and rows[0]["line"] == "3" and rows[0]["reason"] == "empty"
    assert load_captions(tmp_path / "caps").summary["rejected"] == 13
    # without --report (and with --json, which printed counts only) every rejected row is
    # still beside the captions, and the JSON says where
    rc = main(["captions", "import", str(EXAMPLES / "captions_bad.csv"), "--scenes",
               str(scenes_dir), "--out", str(tmp_path / "caps2"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["report"] == str(tmp_path / "caps2" / "rejected.csv")
    with open(out["report"], encoding="utf-8", newline="") as f:
        assert list(csv.DictReader(f)) == rows
    caps2 = load_captions(tmp_path / "caps2")
    assert caps2.summary["rejected_rows"] == "rejected.csv" and len(caps2) == 2


def test_scene_split_is_authoritative_for_vocab_build(tmp_path, scenes_dir, scenes, capsys):
    """`vocab build --splits` takes a scene-joined caption in its scene's split (the one
    training uses), also from a captions dataset that stored the CSV's split; the import
    reports the disagreements; an unknown split name is an error."""
    caps = tmp_path / "caps"
    assert main(["captions", "import", str(EXAMPLES / "captions_example.csv"), "--scenes",
                 str(scenes_dir), "--out", str(caps)]) == 0
    out = capsys.readouterr().out
    assert "3 captions declare a split other than their scene's (lines 11, 12, 21)" in out
    # as an older import stored it: the CSV's split
    res = import_captions(EXAMPLES / "captions_example.csv", scenes)
    with open(EXAMPLES / "captions_example.csv", newline="") as f:
        declared = [row[6] for row in csv.reader(f)]  # one line per record in this file
    for r in res.records:
        r["split"] = declared[r["line"] - 1]
    assert sum(r["split"] == "val" for r in res.records) == 3
    write_captions(res, tmp_path / "old", scenes=scenes)
    for d in (caps, tmp_path / "old"):
        assert len(load_captions(d).texts(["train"])) == 17
        v = tmp_path / f"v_{d.name}"
        assert main(["vocab", "build", "--captions", str(d), "--out", str(v), "--glove", "none",
                     "--min-freq", "1", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["captions"] == 17
        # no scene of the example hashes to val: the val-marked captions are not val
        assert main(["vocab", "build", "--captions", str(d), "--out", str(v) + "val",
                     "--glove", "none", "--splits", "val"]) == 1
        assert "no captions in split" in capsys.readouterr().err
    assert main(["vocab", "build", "--captions", str(caps), "--out", str(tmp_path / "w"),
                 "--glove", "none", "--splits", "train,tset"]) == 2
    err = capsys.readouterr().err
    assert "tset" in err and "unknown split" in err and not (tmp_path / "w").exists()
    assert main(["vocab", "build", "--captions", str(caps), "--out", str(tmp_path / "w"),
                 "--glove", "none", "--splits", "training,dev", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["splits"] == ["train", "val"]


def test_cli_import_errors(tmp_path, scenes_dir, capsys):
    assert main(["captions", "import", str(EXAMPLES / "captions_example.csv"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "--scenes" in capsys.readouterr().err
    assert main(["captions", "import", str(tmp_path / "none.csv"), "--scenes",
                 str(scenes_dir), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "none.csv" in err and "Traceback" not in err
    assert main(["captions", "import", str(EXAMPLES / "captions_example.csv"), "--scenes",
                 str(tmp_path / "noscenes"), "--out", str(tmp_path / "o")]) == 1


# ---------------------------------------------------------------------------- BDD-X
def test_bddx_crafted(tmp_path):
    cols = ["Input.Video"] + [f"Answer.{k}{f}" for k in (1, 2)
                              for f in ("start", "end", "action", "justification")]
    rows = [
        ["http://x/v1.mov", "0", "5", "The car slows", "because the light is red.",
         "6", "9", "The car stops", ""],
        [""] * 9,
        ["http://x/v2.mov", "0", "4", "The car accelerates", "because traffic is clear.",
         "", "", "", ""],
        ["http://x/v3.mov", "0", "4", "The car turns", "", "7", "5", "The car stops", "x"],
        ["http://x/v1.mov", "0", "5", "The car slows", "because the light is red.",
         "", "", "", ""],
    ]
    with open(tmp_path / "BDD-X-Annotations_v1.csv", "w", newline="") as f:
        csv.writer(f).writerows([cols] + rows)
    (tmp_path / "train.txt").write_text("1_v1\n3_v3\n")
    (tmp_path / "val.txt").write_text("")
    (tmp_path / "test.txt").write_text("")
    res = import_bddx(tmp_path)
    _check_reconciled(res)
    assert res.rows == 6
    assert [r["caption"] for r in res.records] == [
        "The car slows because the light is red.", "The car stops", "The car turns"]
    assert res.reasons == {"no split": 1, "bad time": 1, "duplicate": 1}
    assert res.records[0]["split"] == "train" and res.records[0]["start_time"] == 0.0


def _bddx_csv(folder):
    cols = ["Input.Video"] + [f"Answer.1{f}" for f in ("start", "end", "action", "justification")]
    with open(folder / "BDD-X-Annotations_v1.csv", "w", newline="") as f:
        csv.writer(f).writerows([cols, ["http://x/v1.mov", "0", "5", "The car slows", "."],
                                 ["http://x/v2.mov", "0", "4", "The car stops", "."]])


def test_bddx_split_lists_all_or_none(tmp_path, capsys):
    _bddx_csv(tmp_path)
    (tmp_path / "train.txt").write_text("1_v1\n")
    (tmp_path / "val.txt").write_text("2_v2\n")
    with pytest.raises(CaptionError, match=r"split list\(s\) test.txt missing \(found "
                       r"train.txt, val.txt\)") as e:
        import_bddx(tmp_path)
    assert str(tmp_path) in str(e.value)
    args = ["captions", "import", str(tmp_path), "--format", "bddx", "--out"]
    assert main(args + [str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "test.txt missing" in err and "Traceback" not in err
    (tmp_path / "test.txt").write_bytes(b"3_v3\n4_caf\xff\n")
    with pytest.raises(CaptionError, match=r"test.txt: line 2: not UTF-8 \(byte 0xff\)"):
        import_bddx(tmp_path)
    (tmp_path / "test.txt").write_text("")
    res = import_bddx(tmp_path)
    assert [r["split"] for r in res.records] == ["train", "val"]
    assert res.summary()["split_lists"] is True
    for f in ("train.txt", "val.txt", "test.txt"):
        (tmp_path / f).unlink()
    assert main(args + [str(tmp_path / "o")]) == 0
    assert "no train/val/test.txt split lists" in capsys.readouterr().out


def test_bddx_real_and_cli(tmp_path, capsys):
    folder = REAL / "bdd_x"
    if not folder.exists():
        pytest.skip(f"real data sample {folder} is not present (../shared/data/real)")
    res = import_bddx(folder)
    _check_reconciled(res)
    assert res.accepted > 26000
    s = res.summary()
    assert s["splits"]["train"] > 5 * s["splits"]["val"] > 0
    rc = main(["captions", "import", str(folder), "--format", "bddx", "--out",
               str(tmp_path / "bddx"), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rows"] == out["accepted"] + out["rejected"] == res.rows


# ---------------------------------------------------------------------------- writer
def random_scene(i: int, rng: random.Random):
    """A scene with random kinematics and a random SUMO ground-truth block."""
    n = rng.randint(1, 4)
    trajs, agents = [], []
    for k in range(n):
        v0 = rng.uniform(0, 15)
        v1 = max(0.0, v0 + rng.uniform(-8, 8))
        sp = np.r_[np.full(20, v0), np.linspace(v0, v1, 30)]
        yr = np.r_[np.zeros(25), np.full(20, rng.choice([0, 0, 0.8, -0.8, 1.6])), np.zeros(5)]
        trajs.append(EX.trajectory(k * 12.0, rng.choice([0, 3.5]), 0, sp, yr))
        ids = [f"veh{j}" for j in range(n)] + ["other"]
        stops = [[rng.randint(10, 40), 49]] if rng.random() < 0.2 else []
        agents.append({
            "vehicle_id": f"veh{k}", "vtype": rng.choice(["passenger", "truck", "bus"]),
            "lane_changes": [[rng.randint(20, 45), rng.choice(["left", "right"])]]
            if rng.random() < 0.3 else [],
            "junctions": [[rng.randint(15, 40), 49, rng.choice(["left", "right", "straight",
                                                                 "uturn"]), "J"]]
            if rng.random() < 0.5 else [],
            "stops": stops,
            "leader": [rng.choice(ids)] * 50 if rng.random() < 0.5 else [""] * 50,
            "yields": [[rng.randint(15, 35), rng.choice(ids)]] if rng.random() < 0.3 else [],
        })
    meta = {"sumo": {"net": {"kind": "grid", "seed": i, "junction_type":
                             rng.choice(["priority", "traffic_light"])}, "agents": agents}}
    return EX.make_scene(f"r{i:04d}", trajs, meta=meta if rng.random() < 0.8 else {})


def test_writer_is_deterministic_and_seeded():
    scenes = EX.example_scenes()
    a = [caption_scene(s, seed=3, per_agent=2)[0] for s in scenes]
    b = [caption_scene(s, seed=3, per_agent=2)[0] for s in scenes]
    c = [caption_scene(s, seed=4, per_agent=2)[0] for s in scenes]
    assert a == b
    assert a != c
    flat = [r for rows in a for r in rows]
    assert all(r["annotator"] == WRITER for r in flat)
    for s, rows in zip(scenes, a):  # per_agent distinct paraphrases per agent
        for tid in {r["track_id"] for r in rows}:
            caps = [r["caption"] for r in rows if r["track_id"] == tid]
            assert len(caps) == len(set(caps)) == 2


def test_writer_uses_sumo_ground_truth():
    s1 = EX.example_scenes()[0]
    rows = [r for k in range(10) for r in caption_scene(s1, seed=k)[0]]
    veh0 = " ".join(r["caption"] for r in rows if r["track_id"] == "veh0").lower()
    assert "left" in veh0                               # the junction passage turns left
    assert re.search(r"agent 2|the car ahead|another|an agent|a vehicle", veh0)
    veh2 = [r["caption"] for r in rows if r["track_id"] == "veh2"]
    assert all(re.search(r"stop|stationary|wait|still|put|standstill", c) for c in veh2)
    assert {r["_source"] for r in rows} == {"sumo"}


def test_writer_without_meta_describes_geometry():
    scenes = [s.replace(meta={}) for s in EX.example_scenes()]
    rows = [r for k in range(8) for s in scenes for r in caption_scene(s, seed=k)[0]]
    assert {r["_source"] for r in rows} == {"geometry"}
    by = lambda sid, tid: " ".join(r["caption"] for r in rows  # noqa: E731
                                   if (r["scenario_id"], r["track_id"]) == (sid, tid)).lower()
    assert "left" in by("example-0001", "veh0")          # turns left
    assert "left" in by("example-0002", "veh0")          # lane change to the left
    assert "right" in by("example-0004", "veh0")         # lane change to the right
    assert re.search(r"stop|halt|pulls up", by("example-0003", "veh0"))


def test_writer_vocabulary_is_rich_with_connectives_and_references():
    rng = random.Random(0)
    words, caps = set(), []
    for i in range(600):
        for r in caption_scene(random_scene(i, rng), seed=0)[0]:
            caps.append(r["caption"])
            words.update(re.findall(r"[a-z]+", r["caption"].lower()))
    assert len(words) >= 150, len(words)
    text = " ".join(caps).lower()
    for w in ("then", "because", "while", "behind agent", "an agent", "before", "after"):
        assert w in text, w
    assert all(len(c) <= 300 and c.endswith(".") for c in caps)


def test_written_csv_imports_cleanly_and_references_map(tmp_path, scenes_dir, scenes, capsys):
    out = tmp_path / "w.csv"
    rc = main(["captions", "write", str(scenes_dir), "--out", str(out), "--seed", "1",
               "--per-agent", "3", "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["captions"] > 0 and s["from_sumo_meta"] == s["captions"]
    assert main(["captions", "write", str(scenes_dir), "--out", str(out)]) == 1  # exists
    capsys.readouterr()
    res = import_captions(out, scenes)
    assert res.rejected == 0 and res.accepted == s["captions"]
    assert all(r["machine_written"] for r in res.records)
    from nlcap.vocab.natural import tokenize

    for r in res.records:
        toks = tokenize(r["caption"], r["agent_slots"])
        for k in re.findall(r"agent (\d+)", r["caption"]):
            slot = r["agent_slots"][int(k) - 1]
            assert slot >= 0 and f"Agent#{slot + 1}" in toks


def test_leader_per_step_reads_both_forms():
    from nlcap.annotation.writer import leader_per_step

    runs = leader_per_step([[0, 2, "a"], [5, 60, "b"], [3, 4, ""]], 8)
    assert runs == ["a", "a", "a", "", "", "b", "b", "b"]
    assert leader_per_step(["x", "", "y"], 4) == ["x", "", "y", ""]
    assert leader_per_step([], 2) == ["", ""]


def test_writer_leaves_out_a_turn_done_before_t0():
    """A left-turn passage entered before t = 0 whose heading hardly changes afterwards
    (+91 deg before, +8 after in a SUMO window) was captioned "turns to the left"."""
    t = np.arange(50, dtype=np.float64)
    straight = np.stack([8.0 * 0.1 * t, np.zeros(50)], 1)  # along +x all window

    def caps(junction):
        meta = {"sumo": {"net": {"kind": "grid", "junction_type": "priority"}, "agents": [
            {"vehicle_id": "veh0", "vtype": "passenger", "lane_changes": [], "stops": [],
             "junctions": [junction], "leader": [""] * 50, "yields": []}]}}
        s = EX.make_scene("turn", [straight], meta=meta)
        return " ".join(r["caption"] for k in range(12) for r in caption_scene(s, seed=k)[0])

    assert "left" not in caps([0, 22, "left", "J"]).lower()
    assert "left" in caps([25, 40, "left", "J"]).lower()  # a turn ahead is SUMO's record
    # a turn under way at t = 0 with most of it ahead is still narrated: 90 deg to the left
    # over steps 15-35, of which about 70 deg lie after t = 0
    yaw = np.clip((t - 15) / 20, 0, 1) * np.pi / 2
    turning = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * 0.8, axis=0)

    def caps_of(traj, junction):
        meta = {"sumo": {"net": {"kind": "grid", "junction_type": "priority"}, "agents": [
            {"vehicle_id": "veh0", "vtype": "passenger", "lane_changes": [], "stops": [],
             "junctions": [junction], "leader": [""] * 50, "yields": []}]}}
        s = EX.make_scene("turn2", [traj], meta=meta)
        return " ".join(r["caption"] for k in range(12) for r in caption_scene(s, seed=k)[0])

    assert "left" in caps_of(turning, [15, 35, "left", "J"]).lower()
