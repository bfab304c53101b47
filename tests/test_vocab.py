"""Natural vocabulary: spaCy tokenization and normalisation, agent references, building,
HF tokenizer round trip, the shipped synthetic vocabulary, `nlcap vocab build`."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from nlcap.annotation.captions import import_bddx, import_captions, write_captions
from nlcap.cli import main
from nlcap.vocab import (SYNTHETIC_WORDS, NaturalVocabulary, SyntheticVocabulary,
                         load_vocabulary, save_hf_tokenizer, tokenize, tokenize_many)
from nlcap.vocab.base import AGENT_TOKENS, SPECIALS

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.mark.parametrize("text,tokens", [
    ("The agent slows down.", ["the", "agent", "slows", "down"]),
    ("It's turning LEFT!!", ["it", "'s", "turning", "left"]),
    ("It\u2019s stopping\u2014then goes", ["it", "'s", "stopping", "then", "goes"]),
    ("The ego agent yields", ["the", "agent", "yields"]),
    ("the ego-agent yields", ["the", "agent", "yields"]),
    ("drives at 10mph in the 2nd lane", ["drives", "at", "10", "mph", "in", "the", "2nd", "lane"]),
    # a missing space after "agent K" lost the reference ("2,then" stayed one word)
    ("slows behind agent 2,then turns", ["slows", "behind", "Agent#2", "then", "turns"]),
    ("follows agent 2.Then it stops", ["follows", "Agent#2", "then", "it", "stops"]),
    ("at 3.5 m/s", ["at", "3.5", "m", "s"]),
    ("the colour of the kerb", ["the", "color", "of", "the", "curb"]),
    ("makes a uturn", ["makes", "a", "u", "turn"]),
    ("makes a u-turn", ["makes", "a", "u", "turn"]),
    ("slows down.and stops", ["slows", "down", "and", "stops"]),
    ("stops (left/right)", ["stops", "left", "right"]),
    ("stays 3 meters behind car 2", ["stays", "3", "meters", "behind", "Agent#2"]),
    ("the car 3 m ahead", ["the", "car", "3", "m", "ahead"]),
    # abbreviations of single letters stay one token, periods kept, as GloVe has them;
    # no other token keeps a period
    ("U.S. road, i.e. here", ["u.s.", "road", "i.e.", "here"]),
    ("e.g. at 5 p.m. in lane b.", ["e.g.", "at", "5", "p.m.", "in", "lane", "b"]),
    ("lane a.then the u.s.army", ["lane", "a", "then", "the", "u.s.", "army"]),
])
def test_normalisation(text, tokens):
    assert tokenize(text) == tokens


def test_agent_references_map_to_slots():
    slots = [0, 2, -1, 1]  # scene agent 1 -> slot 0, agent 2 -> slot 2, agent 3 unselected
    t = tokenize("Agent 2 follows agent #4, yields to agent3 and to agent number 1; agent 3 "
                 "and agent 9 wait", slots)
    assert t == ["Agent#3", "follows", "Agent#2", "yields", "to", "agent", "and", "to",
                 "Agent#1", "agent", "and", "agent", "wait"]
    # no scene: the number is the slot itself (1..4), others stay a plain noun
    assert tokenize("behind agent 2 and vehicle 5") == ["behind", "Agent#2", "and", "vehicle"]


def test_tokenize_many_matches_tokenize():
    texts = ["The agent slows down behind agent 2.", "A car turns right, then stops.", ""]
    slots = [[1, 0], None, None]
    assert tokenize_many(texts, slots) == [tokenize(t, s) for t, s in zip(texts, slots)]
    with pytest.raises(ValueError):
        tokenize_many(texts, [None])


def test_build_min_freq_max_size_and_ids():
    caps = ["the agent slows down"] * 3 + ["the agent turns left"] * 2 + ["a rare word"]
    v = NaturalVocabulary.build(caps, min_freq=2)
    assert v.itos[:4] == list(SPECIALS) and v.itos[4:8] == list(AGENT_TOKENS)
    assert v.words[4:] == ["agent", "the", "down", "slows", "left", "turns"]  # freq, then a-z
    assert "rare" not in v.stoi and v.encode_text("a rare word")[1:-1] == [v.unk_id] * 3
    assert v.agent_token_ids == [4, 5, 6, 7]
    small = NaturalVocabulary.build(caps, min_freq=1, max_size=10)
    assert small.size == 10 and small.words[4:] == ["agent", "the"]
    with pytest.raises(ValueError, match="max_size"):
        NaturalVocabulary.build(caps, max_size=5)
    with pytest.raises(ValueError, match="min_freq"):
        NaturalVocabulary.build(caps, min_freq=0)
    ids = v.encode_text("The agent slows down behind agent 1", max_len=10)
    assert ids == [1, v.stoi["the"], v.stoi["agent"], v.stoi["slows"], v.stoi["down"],
                   v.unk_id, v.stoi["Agent#1"], 2, 0, 0]
    assert v.decode(ids) == ["the", "agent", "slows", "down", "<unk>", "Agent#1"]


def test_save_load_and_pretrained_tokenizer_round_trip(tmp_path):
    from transformers import PreTrainedTokenizerFast

    caps = ["The agent slows down behind agent 2, then turns left.",
            "The car keeps a steady speed and stays in its lane.",
            "The vehicle yields to agent 3 before turning right."] * 2
    v = NaturalVocabulary.build(caps, min_freq=2)
    v.save(tmp_path)
    w = load_vocabulary(tmp_path)
    assert isinstance(w, NaturalVocabulary) and w.itos == v.itos and w.counts == v.counts
    assert w.settings["min_freq"] == 2
    tok = PreTrainedTokenizerFast.from_pretrained(str(tmp_path))
    assert (tok.pad_token_id, tok.bos_token_id, tok.eos_token_id, tok.unk_token_id) == (0, 1, 2, 3)
    for c in caps + ["An unseen sentence about agent 4."]:
        assert tok(w.normalize(c))["input_ids"] == w.encode_text(c)
    batch = tok([w.normalize(c) for c in caps[:2]], padding="max_length", max_length=16)
    assert batch["input_ids"] == [w.encode_text(c, max_len=16) for c in caps[:2]]
    ids = w.encode_text(caps[0])
    assert tok.decode(ids, skip_special_tokens=True).split() == w.decode(ids)


def test_loading_needs_no_spacy(tmp_path):
    NaturalVocabulary.build(["the agent stops behind agent 1"] * 2).save(tmp_path)
    code = (
        "import sys; sys.modules['spacy'] = None\n"
        "from nlcap.vocab import load_vocabulary, load_hf_tokenizer\n"
        f"v = load_vocabulary({str(tmp_path)!r}); t = load_hf_tokenizer({str(tmp_path)!r})\n"
        "assert t('the agent stops Agent#1')['input_ids'] == v.encode("
        "['the', 'agent', 'stops', 'Agent#1'])\nprint('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_load_rejects_other_normalisation_version(tmp_path):
    NaturalVocabulary.build(["a b"] * 2).save(tmp_path)
    d = json.loads((tmp_path / "vocab.json").read_text())
    d["settings"]["normalization_version"] = 99
    (tmp_path / "vocab.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="normalisation version 99"):
        load_vocabulary(tmp_path)


def test_shipped_synthetic_vocabulary_matches():
    d = ROOT / "vocab" / "synthetic"
    v = load_vocabulary(d)
    assert isinstance(v, SyntheticVocabulary) and tuple(v.words) == SYNTHETIC_WORDS
    from nlcap.vocab import load_hf_tokenizer

    tok = load_hf_tokenizer(d)
    assert tok("SlowDown Yield Agent#1 TurnLeft")["input_ids"] == \
        v.encode(["SlowDown", "Yield", "Agent#1", "TurnLeft"])
    assert v.agent_token_ids == [v.stoi[t] for t in AGENT_TOKENS]


def test_shipped_synthetic_files_are_current(tmp_path):
    v = SyntheticVocabulary()
    v.save(tmp_path)
    save_hf_tokenizer(v, tmp_path)
    shipped = ROOT / "vocab" / "synthetic"
    for name in ("vocab.json", "tokenizer.json"):
        assert json.loads((tmp_path / name).read_text()) == \
            json.loads((shipped / name).read_text()), name


def _captions_dir(tmp_path, rows):
    p = tmp_path / "c.csv"
    p.write_text("scenario_id,track_id,caption,split\n" +
                 "".join(f"{s},t,{c},{sp}\n" for s, c, sp in rows))
    res = import_captions(p, None)
    assert res.rejected == 0
    write_captions(res, tmp_path / "caps")
    return tmp_path / "caps"


def test_cli_vocab_build_train_split_only(tmp_path, capsys):
    rows = [(f"s{i}", "The agent slows down behind agent 2.", "train") for i in range(3)]
    rows += [(f"s{i}", "The agent turns left quickly.", "train") for i in range(3, 5)]
    rows += [("v1", "A zebra crosses the road.", "val")] * 1 + \
            [(f"v{i}", "A zebra crosses the road.", "val") for i in range(2, 5)]
    caps = _captions_dir(tmp_path, rows)
    rc = main(["vocab", "build", "--captions", str(caps), "--out", str(tmp_path / "v"),
               "--min-freq", "2", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert {"vocab_size", "glove_coverage", "oov_examples"} <= set(out)
    v = load_vocabulary(tmp_path / "v")
    assert out["vocab_size"] == v.size and "zebra" not in v.stoi and "slows" in v.stoi
    assert out["glove_coverage"] == 1.0 and out["captions"] == 5
    assert out["agent_tokens"] == 3
    for f in ("vocab.json", "tokenizer.json", "embeddings.safetensors", "build.json"):
        assert (tmp_path / "v" / f).is_file()
    from nlcap.vocab.embeddings import load_embeddings

    assert load_embeddings(tmp_path / "v").shape == (v.size, 50)
    # exists -> refuse; --overwrite -> replace; --glove none -> no embeddings
    assert main(["vocab", "build", "--captions", str(caps), "--out", str(tmp_path / "v")]) == 1
    capsys.readouterr()
    assert main(["vocab", "build", "--captions", str(caps), "--out", str(tmp_path / "v"),
                 "--glove", "none", "--overwrite", "--splits", "train,val", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["glove_coverage"] is None and "zebra" in load_vocabulary(tmp_path / "v").stoi
    assert not (tmp_path / "v" / "embeddings.safetensors").exists()
    assert main(["vocab", "build", "--captions", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "w")]) == 1
    assert "nope" in capsys.readouterr().err


def test_bddx_vocabulary_and_glove_coverage():
    folder = REAL / "bdd_x"
    if not folder.exists():
        pytest.skip(f"real data sample {folder} is not present (../shared/data/real)")
    from nlcap.vocab.embeddings import load_vectors, token_coverage

    res = import_bddx(folder)
    train = [r["caption"] for r in res.records if r["split"] == "train"]
    toks = tokenize_many([r["caption"] for r in res.records])
    counts = Counter()
    for t in toks:
        counts.update(t)
    cov = token_coverage(counts, load_vectors())
    v = NaturalVocabulary.build(train, min_freq=2)
    print(f"BDD-X: {len(toks)} captions, {cov['tokens']} tokens, {cov['types']} types, "
          f"GloVe coverage {cov['coverage']:.4%}, vocabulary (train, min_freq 2) {v.size}")
    assert len(toks) > 26000
    assert cov["coverage"] >= 0.97
    assert 500 < v.size < cov["types"] + 8


def _old_vocabulary_init(self, words):
    """Vocabulary.__init__ as it was before the Counter (quadratic ``words.count``)."""
    words = list(words)
    dup = {w for w in words if words.count(w) > 1}
    if dup:
        raise ValueError(f"duplicate vocabulary words: {sorted(dup)}")
    clash = set(words) & set(SPECIALS)
    if clash:
        raise ValueError(f"vocabulary words clash with specials: {sorted(clash)}")
    self.itos = list(SPECIALS) + words
    self.stoi = {w: i for i, w in enumerate(self.itos)}


def test_vocabulary_init_same_output_as_the_quadratic_one(tmp_path, monkeypatch):
    import time

    from nlcap.vocab.base import Vocabulary

    counts = Counter({"the": 9, "agent": 7, "slows": 3, "down": 3, "zebra": 2, "left": 2,
                      "caf\u00e9": 2, "rare": 1})
    new = NaturalVocabulary.from_counts(counts, min_freq=1)
    new.save(tmp_path / "new")
    bad = ["b", "a", "b", "c", "a"]
    with pytest.raises(ValueError) as e_new:
        Vocabulary(bad)
    with monkeypatch.context() as m:
        m.setattr(Vocabulary, "__init__", _old_vocabulary_init)
        old = NaturalVocabulary.from_counts(counts, min_freq=1)
        old.save(tmp_path / "old")
        with pytest.raises(ValueError) as e_old:
            Vocabulary(bad)
    assert str(e_new.value) == str(e_old.value) == "duplicate vocabulary words: ['a', 'b']"
    assert new.itos == old.itos and new.stoi == old.stoi
    for f in ("vocab.json", "tokenizer.json", "tokenizer_config.json"):
        assert (tmp_path / "new" / f).read_bytes() == (tmp_path / "old" / f).read_bytes(), f
    # linear: 60k words take milliseconds (the quadratic check took about half a minute)
    words = [f"w{i}" for i in range(60_000)]
    t = time.perf_counter()
    v = NaturalVocabulary(words)
    assert time.perf_counter() - t < 5.0 and v.size == 60_000 + len(SPECIALS) + 4


def test_invisible_characters_are_dropped_and_has_words_matches_tokenize():
    from nlcap.vocab.natural import has_words

    assert tokenize("slo\u00adwly") == ["slowly"]
    assert tokenize("the a\u200bgent\ufeff stops") == ["the", "agent", "stops"]
    assert tokenize("\u200b\u00ad") == [] and tokenize("...!!!") == []
    texts = ["...", "-- ,,, ??", "\u200b", "\u00ad\ufeff", "x", "1", "agent 2", "ego agent",
             "The agent stops.", "\u2014", "\u00e9", "_", "#", "___a", "\u0663"]
    assert [has_words(t) for t in texts] == [bool(tokenize(t)) for t in texts]
    assert [has_words(t) for t in texts[:4]] == [False] * 4


def test_abbreviations_are_glove_tokens():
    from nlcap.vocab.embeddings import load_vectors

    kv = load_vectors()
    toks = tokenize("The U.S. car, e.g. at 9 a.m., stops in lane b.")
    assert toks == ["the", "u.s.", "car", "e.g.", "at", "9", "a.m.", "stops", "in", "lane", "b"]
    assert all(t in kv.key_to_index for t in toks)
    assert not any(t.endswith(".") for t in tokenize("the car in lane b. stops. mr. x"))


def test_cli_vocab_build_reports_the_captions_max_tokens_cuts(tmp_path, capsys):
    long = "The agent slows down gently behind the other car and then turns left."  # 13
    rows = [(f"s{i}", long, "train") for i in range(3)] + \
        [(f"t{i}", "The agent stops.", "train") for i in range(5)]
    caps = _captions_dir(tmp_path, rows)
    args = ["vocab", "build", "--captions", str(caps), "--glove", "none", "--min-freq", "1"]
    assert main(args + ["--out", str(tmp_path / "v"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["max_tokens"] == 10 and out["captions_over_max_tokens"] == 3
    assert out["share_over_max_tokens"] == 3 / 8
    assert out["tokens_per_caption"] == {"mean": 6.75, "median": 3, "p90": 13, "max": 13}
    assert json.loads((tmp_path / "v" / "build.json").read_text())["captions_over_max_tokens"] == 3
    assert main(args + ["--out", str(tmp_path / "w"), "--max-tokens", "15"]) == 0
    text = capsys.readouterr().out
    assert "0 of 8 captions (0.0 %) have more than max_tokens - 2 = 13 words" in text
    assert main(args + ["--out", str(tmp_path / "x"), "--max-tokens", "2"]) == 2
    # the model's default is the report's default
    from nlcap.model import NlcapConfig

    assert NlcapConfig.for_vocabulary(NaturalVocabulary(["a"])).max_tokens == 10


@pytest.mark.parametrize("body", [b'{"kind": "natural", "words": [', b"\xff\xfe{}", b"[1, 2]"])
def test_corrupt_vocab_json_names_the_file(tmp_path, body):
    (tmp_path / "vocab.json").write_bytes(body)
    with pytest.raises(ValueError, match="not a valid vocabulary file") as e:
        load_vocabulary(tmp_path)
    assert str(tmp_path / "vocab.json") in str(e.value)
