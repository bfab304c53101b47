"""The natural-language vocabulary: spaCy tokenization, normalisation, agent references.

Tokenization (:func:`tokenize`) runs spaCy's rule-based English tokenizer from a *blank*
pipeline (``spacy.blank("en")``: no model, nothing downloaded), with this normalisation,
in order (version :data:`NORMALIZATION_VERSION`):

1. Unicode NFKC; invisible format characters (category Cf: soft hyphen, zero-width
   space, BOM...) dropped; typographic quotes and dashes become ASCII (``’`` -> ``'``);
   lower-case.
2. ``#``, slashes and brackets are split off (``agent#2`` -> ``agent # 2``); punctuation
   glued between two words or to the start of a word is a break (``down.and`` ->
   ``down and``, ``.because`` -> ``because``), except in abbreviations of single letters
   (``u.s.``, ``e.g.``, ``a.m.``); digits are split from letters
   (``agent2`` -> ``agent 2``, ``10mph`` -> ``10 mph``) except ordinals (``2nd`` stays).
3. spaCy tokenizes; every token without a letter or digit (punctuation, symbols) is
   removed, and final periods are removed from the others except those abbreviations,
   which stay one token with their periods, as GloVe has them (``U.S.`` -> ``u.s.``,
   ``lane b.`` -> ``lane b``). Clitics stay tokens of their own (``it's`` -> ``it 's``,
   ``can't`` -> ``ca n't``, as GloVe has them).
4. Spelling variants are normalised (:data:`SPELLING`: British -> American, a few run-on
   words such as ``uturn`` -> ``u turn``).
5. ``ego agent`` -> ``agent``.
6. Explicit agent references -- ``agent K``, ``agent #K``, ``agent number K``, and the same
   with ``vehicle`` or ``car`` (but not ``car 3 meters``: a number followed by a unit is a
   quantity) -- become the token ``Agent#k`` where ``k`` is the 1-based *slot* of that agent
   in :func:`nlcap.data.select_agents`, so agent attention works on natural language too.
   ``K`` is the 1-based index of the agent in the scene's agent order (the caption
   contract, annotation/README.md); ``agent_slots[K-1]`` gives its 0-based slot, or -1 when
   the agent is not among the selected agents: then the reference becomes the plain noun
   (``agent``). Without ``agent_slots`` (free text, no scene) ``K`` is taken as the slot
   itself (1..4; other numbers become the noun). Other numbers stay as they are.

The official code of the paper maps *every* number to an agent slot; we map only explicit
references, so "2 lanes" keeps its meaning.

A :class:`NaturalVocabulary` is built from the training captions (:meth:`NaturalVocabulary.build`)
with a minimum frequency and a maximum size. Ids: ``<pad>`` 0, ``<bos>`` 1, ``<eos>`` 2,
``<unk>`` 3, then ``Agent#1..#4`` (always present), then the words by descending frequency
(ties alphabetical). :meth:`NaturalVocabulary.save` writes ``vocab.json`` (the base format,
with the counts and settings) and a Hugging Face ``tokenizers`` WordLevel tokenizer
(``tokenizer.json``, ``tokenizer_config.json``, ``special_tokens_map.json``) that
``transformers.PreTrainedTokenizerFast.from_pretrained(dir)`` loads. That tokenizer splits on
whitespace only: feed it :meth:`NaturalVocabulary.normalize` output (spaCy is needed to
normalise raw text, never to load a vocabulary).
"""

from __future__ import annotations

import json
import re
import threading
import unicodedata
from collections import Counter
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from .base import AGENT_TOKENS, BOS, EOS, PAD, SPECIALS, UNK, VOCAB_KINDS, Vocabulary

#: Still 1 after the rules for invisible (Cf) characters and single-letter abbreviations
#: were added: they change the tokens of none of the 26,222 BDD-X captions, so vocabularies
#: built before them stay loadable (one built from text with "u.s." may hold "u", "s.").
NORMALIZATION_VERSION = 1

#: Spelling variants -> the form used in the vocabulary (GloVe 6B has both, but one word
#: should have one id). Values with a space expand to several tokens.
SPELLING: dict[str, str] = {
    "colour": "color", "colours": "colors", "coloured": "colored",
    "centre": "center", "centres": "centers", "centred": "centered",
    "kerb": "curb", "kerbs": "curbs", "tyre": "tire", "tyres": "tires",
    "manoeuvre": "maneuver", "manoeuvres": "maneuvers", "manoeuvring": "maneuvering",
    "manoeuvred": "maneuvered", "behaviour": "behavior", "behaviours": "behaviors",
    "signalling": "signaling", "signalled": "signaled", "travelling": "traveling",
    "travelled": "traveled", "metre": "meter", "metres": "meters", "kilometre": "kilometer",
    "kilometres": "kilometers", "neighbouring": "neighboring", "neighbour": "neighbor",
    "grey": "gray", "analyse": "analyze", "licence": "license", "storey": "story",
    "programme": "program", "favour": "favor", "accross": "across", "thru": "through",
    "untill": "until", "infront": "in front", "uturn": "u turn", "uturns": "u turns",
    "lanechange": "lane change", "lanechanges": "lane changes", "stopsign": "stop sign",
    "stoplight": "stop light", "stoplights": "stop lights",
}

#: Nouns that, followed by a number, make an explicit agent reference.
REFERENCE_NOUNS = frozenset({"agent", "vehicle", "car"})
#: A number followed by one of these is a quantity, not an agent reference.
UNITS = frozenset({
    "m", "meter", "meters", "metre", "metres", "km", "kilometer", "kilometers", "ft", "feet",
    "foot", "yard", "yards", "mile", "miles", "s", "sec", "secs", "second", "seconds", "min",
    "mins", "minute", "minutes", "hour", "hours", "h", "mph", "kph", "kmh", "lane", "lanes",
    "time", "times", "degree", "degrees", "percent", "more", "other", "others", "of",
})

_TRANSLATE = str.maketrans({
    "\u2018": "'", "\u2019": "'", "\u201a": "'", "\u201b": "'", "\u2032": "'",
    "\u201c": '"', "\u201d": '"', "\u201e": '"', "\u2033": '"',
    "\u2010": "-", "\u2011": "-", "\u2012": "-", "\u2013": "-", "\u2014": "-", "\u2212": "-",
    "#": " # ", "/": " / ", "(": " ( ", ")": " ) ", "[": " [ ", "]": " ] ",
})
# one pass: punctuation glued between two words (or a number and a word: "agent 2,then")
# or to the start of a word -> a space
# (but not the period after a single letter that a letter and a period follow: "u.s.",
# "e.g.", "a.m." stay whole); letters|digits -> a space
# (but not before ordinal suffixes: "2nd" stays)
_SPLITS = re.compile(r"(?:(?<=[^\W_])|(?<!\S))"
                     r"(?!(?<![^\W_][^\W\d_])(?<=[^\W\d_])\.(?=[^\W\d_]\.))"
                     r"[.,;:!?]+(?=[^\W\d_])|(?<=[^\W\d_])(?=\d)"
                     r"|(?<=\d)(?=[^\W\d_])(?!(?:st|nd|rd|th)\b)")
# an abbreviation of single letters whose last period spaCy split off ("u.s" of "u.s.")
_ABBR_CUT = re.compile(r"(?:[^\W\d_]\.)+[^\W\d_]")
_ABBR = re.compile(r"(?:[^\W\d_]\.){2,}")
_WORDLIKE = re.compile(r"[^\W_]")
_REF_FILLERS = frozenset({"number", "no", "nr", "num"})

_NLP = None
_NLP_LOCK = threading.Lock()


def spacy_tokenizer():
    """spaCy's English tokenizer from a blank pipeline (created once; no model needed)."""
    global _NLP
    if _NLP is None:
        with _NLP_LOCK:
            if _NLP is None:
                import spacy

                _NLP = spacy.blank("en")
    return _NLP.tokenizer


def _prepare(text: str) -> str:
    if not text.isascii():
        text = unicodedata.normalize("NFKC", text)
        # invisible format characters (category Cf: soft hyphen, zero-width space / joiners,
        # BOM, bidi marks) are dropped, so "slo\u00adwly" is "slowly", not a word of its own
        if any(unicodedata.category(c) == "Cf" for c in text):
            text = "".join(c for c in text if unicodedata.category(c) != "Cf")
    return _SPLITS.sub(" ", text.translate(_TRANSLATE).lower())


def has_words(text: str) -> bool:
    """Whether :func:`tokenize` gives at least one token (a letter or digit survives the
    normalisation); cheap, no spaCy. A caption of punctuation, symbols or invisible
    characters only has none."""
    return _WORDLIKE.search(_prepare(text)) is not None


_SPECIAL_FIRST = REFERENCE_NOUNS | {"ego"}


def _finish(raw: Iterable[str], agent_slots: Sequence[int] | None) -> list[str]:
    toks: list[str] = []
    special = False
    for t in raw:
        if not (t.isalnum() or _WORDLIKE.search(t)):
            continue  # punctuation / symbols
        if "." in t and not t.isalnum():
            t = _dotted(t)
        s = SPELLING.get(t)
        if s is None:
            toks.append(t)
            if t in _SPECIAL_FIRST:
                special = True
        else:
            toks.extend(s.split())
    if not special:
        return toks
    out: list[str] = []
    i, n = 0, len(toks)
    while i < n:
        t = toks[i]
        if t == "ego" and i + 1 < n and toks[i + 1] == "agent":
            i += 1
            continue
        if t in REFERENCE_NOUNS and i + 1 < n:
            j = i + 1
            if toks[j] in _REF_FILLERS and j + 1 < n and toks[j + 1].isdigit():
                j += 1
            num = toks[j]
            if num.isdigit() and num.isascii() and not (j + 1 < n and toks[j + 1] in UNITS):
                out.append(agent_token(int(num), agent_slots) or t)
                i = j + 1
                continue
        out.append(t)
        i += 1
    return out


def _dotted(t: str) -> str:
    """A single-letter abbreviation keeps its periods, as GloVe has it ("u.s" and "u.s."
    -> "u.s."); any other token loses its final periods ("b." of "lane b." -> "b")."""
    if _ABBR_CUT.fullmatch(t):
        return t + "."
    if t.endswith(".") and not _ABBR.fullmatch(t):
        return t.rstrip(".")
    return t


def agent_token(number: int, agent_slots: Sequence[int] | None) -> str | None:
    """``Agent#k`` for scene agent ``number`` (1-based), or None if it has no slot."""
    if agent_slots is None:
        slot = number - 1
    else:
        if not 1 <= number <= len(agent_slots):
            return None
        slot = int(agent_slots[number - 1])
    if 0 <= slot < len(AGENT_TOKENS):
        return AGENT_TOKENS[slot]
    return None


def tokenize(text: str, agent_slots: Sequence[int] | None = None) -> list[str]:
    """Normalised tokens of one caption (see the module docstring for the rules).

    ``agent_slots[i]``: the 0-based slot of scene agent ``i`` in ``select_agents``, or -1.
    """
    return _finish((t.text for t in spacy_tokenizer()(_prepare(text))), agent_slots)


def tokenize_many(texts: Iterable[str],
                  agent_slots: Iterable[Sequence[int] | None] | None = None,
                  batch_size: int = 1000) -> list[list[str]]:
    """:func:`tokenize` over many captions (spaCy's ``pipe``), with the same result."""
    texts = list(texts)
    slots = [None] * len(texts) if agent_slots is None else list(agent_slots)
    if len(slots) != len(texts):
        raise ValueError(f"tokenize_many: {len(texts)} texts but {len(slots)} agent_slots")
    docs = spacy_tokenizer().pipe((_prepare(t) for t in texts), batch_size=batch_size)
    return [_finish((w.text for w in d), s) for d, s in zip(docs, slots)]


class NaturalVocabulary(Vocabulary):
    """Words of human captions behind the :class:`~nlcap.vocab.base.Vocabulary` interface."""

    kind = "natural"

    def __init__(self, words: Sequence[str], counts: Mapping[str, int] | None = None,
                 settings: Mapping | None = None):
        words = list(words)
        missing = [t for t in AGENT_TOKENS if t not in words]
        super().__init__(missing + words)
        self.counts: dict[str, int] = {w: int(c) for w, c in (counts or {}).items()}
        self.settings: dict = dict(settings or {})

    # ------------------------------------------------------------------ text
    @staticmethod
    def tokenize(text: str, agent_slots: Sequence[int] | None = None) -> list[str]:
        return tokenize(text, agent_slots)

    def normalize(self, text: str, agent_slots: Sequence[int] | None = None) -> str:
        """The normalised caption as one space-separated string (the HF tokenizer's input)."""
        return " ".join(tokenize(text, agent_slots))

    def encode_text(self, text: str, agent_slots: Sequence[int] | None = None,
                    max_len: int | None = None) -> list[int]:
        """Ids of ``<bos> tokens <eos>`` (padded to ``max_len``); unknown words -> ``<unk>``."""
        return self.encode(tokenize(text, agent_slots), max_len=max_len)

    def unknown_rate(self, token_lists: Iterable[Sequence[str]]) -> float:
        n = unk = 0
        for toks in token_lists:
            n += len(toks)
            unk += sum(1 for t in toks if t not in self.stoi)
        return unk / n if n else 0.0

    # ------------------------------------------------------------------ building
    @classmethod
    def from_counts(cls, counts: Mapping[str, int], min_freq: int = 2,
                    max_size: int | None = None, **settings) -> "NaturalVocabulary":
        """Words seen at least ``min_freq`` times, most frequent first, cut so that the whole
        vocabulary (specials and agent tokens included) has at most ``max_size`` entries."""
        if min_freq < 1:
            raise ValueError(f"min_freq must be >= 1, got {min_freq}")
        fixed = len(SPECIALS) + len(AGENT_TOKENS)
        if max_size is not None and max_size < fixed:
            raise ValueError(f"max_size must be >= {fixed} (specials and agent tokens), "
                             f"got {max_size}")
        words = sorted((w for w, c in counts.items()
                        if c >= min_freq and w not in AGENT_TOKENS and w not in SPECIALS),
                       key=lambda w: (-counts[w], w))
        if max_size is not None:
            words = words[: max_size - fixed]
        settings = {"min_freq": min_freq, "max_size": max_size,
                    "normalization_version": NORMALIZATION_VERSION, **settings}
        kept = {w: int(counts[w]) for w in words}
        kept.update({t: int(counts.get(t, 0)) for t in AGENT_TOKENS})
        return cls(list(AGENT_TOKENS) + words, counts=kept, settings=settings)

    @classmethod
    def build(cls, captions: Iterable[str | tuple[str, Sequence[int] | None]],
              min_freq: int = 2, max_size: int | None = None,
              **settings) -> "NaturalVocabulary":
        """Build from training captions: strings, or ``(caption, agent_slots)`` pairs."""
        texts, slots = [], []
        for c in captions:
            if isinstance(c, str):
                texts.append(c)
                slots.append(None)
            else:
                texts.append(c[0])
                slots.append(c[1])
        counts = Counter()
        for toks in tokenize_many(texts, slots):
            counts.update(toks)
        return cls.from_counts(counts, min_freq=min_freq, max_size=max_size,
                               captions=len(texts), **settings)

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict:
        d = super().to_dict()
        d["settings"] = self.settings
        d["counts"] = self.counts
        return d

    @classmethod
    def from_dict(cls, d: Mapping, directory: Path | None = None) -> "NaturalVocabulary":
        where = f"{Path(directory) / 'vocab.json'}" if directory is not None else "vocabulary"
        settings = dict(d.get("settings") or {})
        ver = settings.get("normalization_version", NORMALIZATION_VERSION)
        if ver != NORMALIZATION_VERSION:
            raise ValueError(f"{where}: normalisation version {ver}, this nlcap tokenizes "
                             f"with version {NORMALIZATION_VERSION}; rebuild the vocabulary")
        words = d.get("words")
        if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
            raise ValueError(f"{where}: 'words' must be a list of strings")
        return cls(words, counts=d.get("counts") or {}, settings=settings)

    def save(self, directory: str | Path) -> Path:
        p = super().save(directory)
        save_hf_tokenizer(self, directory)
        return p


def hf_tokenizer(vocab: Vocabulary):
    """A ``transformers.PreTrainedTokenizerFast`` over a WordLevel model with the same ids.

    Input is whitespace-separated normalised tokens; output ``<bos> ... <eos>``.
    """
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.WordLevel(vocab=dict(vocab.stoi), unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.post_processor = processors.TemplateProcessing(
        single=f"{BOS} $A {EOS}", pair=f"{BOS} $A {EOS} $B {EOS}",
        special_tokens=[(BOS, vocab.bos_id), (EOS, vocab.eos_id)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token=BOS, eos_token=EOS,
                                   pad_token=PAD, unk_token=UNK, padding_side="right")


def save_hf_tokenizer(vocab: Vocabulary, directory: str | Path) -> Path:
    """Write the tokenizer files for any vocabulary (natural or synthetic) into ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    fast = hf_tokenizer(vocab)
    fast.save_pretrained(str(d))
    # The HF tokenizer must give the same ids as the vocabulary: check once, at save time.
    got = json.loads((d / "tokenizer.json").read_text())["model"]["vocab"]
    if got != vocab.stoi:
        raise RuntimeError(f"{d}: the saved WordLevel vocabulary differs from the vocabulary")
    return d / "tokenizer.json"


def load_hf_tokenizer(directory: str | Path):
    """Load a tokenizer saved by :func:`save_hf_tokenizer` (no spaCy involved)."""
    from transformers import PreTrainedTokenizerFast

    d = Path(directory)
    if not (d / "tokenizer.json").is_file():
        raise FileNotFoundError(f"{d}: no tokenizer.json here")
    return PreTrainedTokenizerFast.from_pretrained(str(d))


VOCAB_KINDS["natural"] = NaturalVocabulary
