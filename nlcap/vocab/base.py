"""The vocabulary interface every model and metric uses.

Ids: ``<pad>`` is always 0, then ``<bos>`` 1, ``<eos>`` 2, ``<unk>`` 3, then the words.
A description in a batch is ``[M]`` ids: ``<bos>``, content tokens, ``<eos>``, ``<pad>``...;
an agent without a description is all ``<pad>``.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Sequence

PAD, BOS, EOS, UNK = "<pad>", "<bos>", "<eos>", "<unk>"
SPECIALS = (PAD, BOS, EOS, UNK)

AGENT_TOKENS = ("Agent#1", "Agent#2", "Agent#3", "Agent#4")
#: The paper's synthetic language: 12 words and 4 agent references.
SYNTHETIC_WORDS = (
    "MoveFast", "MoveSlow", "Stop", "SpeedUp", "SlowDown", "TurnLeft", "TurnRight",
    "LaneKeep", "LaneChangeLeft", "LaneChangeRight", "Follow", "Yield",
) + AGENT_TOKENS


class Vocabulary:
    """Words <-> ids with the specials first. Subclasses add tokenization of raw text."""

    kind = "base"

    def __init__(self, words: Sequence[str]):
        words = list(words)
        # one pass (a ``words.count`` per word was quadratic: minutes for 100k words)
        dup = [w for w, n in Counter(words).items() if n > 1]
        if dup:
            raise ValueError(f"duplicate vocabulary words: {sorted(dup)}")
        clash = set(words) & set(SPECIALS)
        if clash:
            raise ValueError(f"vocabulary words clash with specials: {sorted(clash)}")
        self.itos: list[str] = list(SPECIALS) + words
        self.stoi: dict[str, int] = {w: i for i, w in enumerate(self.itos)}

    # ids of the specials
    pad_id, bos_id, eos_id, unk_id = 0, 1, 2, 3

    @property
    def size(self) -> int:
        return len(self.itos)

    def __len__(self) -> int:
        return len(self.itos)

    @property
    def words(self) -> list[str]:
        return self.itos[len(SPECIALS):]

    @property
    def agent_token_ids(self) -> list[int]:
        """Ids of Agent#1..#4 (slot k-1 of the selected agents), in slot order."""
        return [self.stoi[t] for t in AGENT_TOKENS if t in self.stoi]

    def token_to_id(self, token: str) -> int:
        return self.stoi.get(token, self.unk_id)

    def id_to_token(self, i: int) -> str:
        return self.itos[int(i)]

    def encode(self, tokens: Sequence[str], max_len: int | None = None) -> list[int]:
        """``<bos> tokens <eos>`` padded with ``<pad>`` to ``max_len`` (truncating content)."""
        ids = [self.token_to_id(t) for t in tokens]
        if max_len is not None:
            ids = ids[: max_len - 2]
        out = [self.bos_id] + ids + [self.eos_id]
        if max_len is not None:
            out += [self.pad_id] * (max_len - len(out))
        return out

    def decode(self, ids: Sequence[int], strip: bool = True) -> list[str]:
        """Content tokens up to the first ``<eos>`` (specials dropped when ``strip``)."""
        out = []
        for i in ids:
            i = int(i)
            if strip and i == self.eos_id:
                break
            if strip and i in (self.pad_id, self.bos_id):
                continue
            out.append(self.itos[i])
        return out

    def to_dict(self) -> dict:
        return {"kind": self.kind, "words": self.words}

    def save(self, directory: str | Path) -> Path:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        p = d / "vocab.json"
        p.write_text(json.dumps(self.to_dict(), indent=1))
        return p


class SyntheticVocabulary(Vocabulary):
    """The paper's 16-word language (see :data:`SYNTHETIC_WORDS`)."""

    kind = "synthetic"

    def __init__(self, words: Sequence[str] = SYNTHETIC_WORDS):
        super().__init__(words)


def load_vocabulary(directory: str | Path) -> Vocabulary:
    """Load what :meth:`Vocabulary.save` wrote (natural vocabularies register their kind)."""
    p = Path(directory) / "vocab.json"
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no vocabulary here") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not a valid vocabulary file ({e}); rebuild it with "
                         "`nlcap vocab build`") from None
    if not isinstance(d, dict):
        raise ValueError(f"{p}: not a valid vocabulary file (a JSON {type(d).__name__}, "
                         "expected an object)")
    kind = d.get("kind")
    if kind not in VOCAB_KINDS and isinstance(kind, str) and kind.isidentifier():
        import importlib
        import importlib.util

        if importlib.util.find_spec(f"nlcap.vocab.{kind}") is not None:
            importlib.import_module(f"nlcap.vocab.{kind}")  # registers the kind
    cls = VOCAB_KINDS.get(kind)
    if cls is None:
        raise ValueError(f"{p}: unknown vocabulary kind {kind!r} (known: {sorted(VOCAB_KINDS)})")
    return cls.from_dict(d, Path(directory)) if hasattr(cls, "from_dict") else cls(d["words"])


VOCAB_KINDS: dict[str, type] = {"synthetic": SyntheticVocabulary}
