"""Human caption import: the caption data contract of ``annotation/README.md`` in code.

:func:`import_captions` reads a caption CSV, joins every row to its scene and agent in a
scene dataset (:func:`nlcap.data.load_scenes`) and returns an :class:`ImportResult` in which
every data record of the file is either accepted or rejected with a reason and its line
numbers: ``rows == accepted + rejected`` always. :func:`import_bddx` reads the BDD-X
textual explanations (no trajectories, no scene join) the same way, as a text source for
tokenizer and vocabulary statistics. :func:`write_captions` stores the accepted captions
as a *captions dataset* (below), atomically; :func:`load_captions` reads it back.

Rejection reasons, checked in this order (:data:`REASONS`):

====================  =========================================================================
``malformed CSV``     the csv module could not parse the record (e.g. a field over 128 KiB)
``not UTF-8``         a field holds bytes that are not valid UTF-8
``too few fields``    fewer fields than the header (a blank line counts as ``empty``)
``too many fields``   more fields than the header (an unquoted comma in a caption?)
``empty``             a blank line, or an empty ``scenario_id``, ``track_id`` or ``caption``
``control characters`` a control character (tab, line break, U+0000-U+001F, U+007F-U+009F,
                      U+2028/2029) in an id or the caption
``too long``          a caption over ``max_chars`` characters (default 300)
``no words``          a caption with no letter or digit once normalised (only punctuation,
                      symbols, or invisible characters such as U+200B): it tokenizes to
                      nothing (:func:`nlcap.vocab.natural.has_words`)
``bad split``         ``split`` other than train / val / test (aliases: validation, dev)
``bad time``          ``start_time`` / ``end_time`` not a number >= 0, or start > end
``unknown scenario``  no scene with this ``scenario_id`` in the scene dataset
``unknown track``     the scene has no agent with this ``track_id``
``duplicate``         same scenario, track and caption (case and spacing ignored) as an
                      earlier accepted row
``no split``          (BDD-X only) the video is in none of the train/val/test lists
====================  =========================================================================

Several captions of one agent are all kept (multiple references for BLEU).

The captions dataset (directory) is a Hugging Face ``datasets`` Arrow dataset
(``save_to_disk``; one row per accepted caption) plus ``captions.json`` (the import summary
and provenance). Columns:

=================  ========  ==================================================================
scenario_id        str       scene id
track_id           str       the captioned agent's track id
agent_index        int32     its index in the scene (-1 without a scene join)
slot               int32     its slot in ``select_agents(scene, max_agents)``, -1 if not selected
agent_slots        [int32]   slot of every scene agent (-1 if not selected); null without a
                             scene join. The tokenizer maps "agent K" to ``agent_slots[K-1]``
caption            str       the caption (NFC, surrounding spaces stripped)
annotator          str       "" if not given; ``machine:...`` marks machine-written captions
start_time         f64/null  seconds after t = 0 that the caption starts to describe
end_time           f64/null  ... and ends
split              str       train / val / test. With a scene join: the scene's split,
                             :func:`default_split` of the scenario id, the one training and
                             evaluation use (a CSV ``split`` that disagrees is kept out and
                             counted: ``split_mismatch`` in ``captions.json``); without one
                             (BDD-X, no scenes): from the CSV or the lists, else
                             :func:`default_split`
line               int32     first line of the record in the source file
source_file        str       source file name
machine_written    bool      ``annotator`` starts with ``machine:``
=================  ========  ==================================================================
"""

from __future__ import annotations

import codecs
import csv
import hashlib
import io
import json
import math
import os
import re
import shutil
import tempfile
import unicodedata
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

from ..data import gc_paused
from ..splits import split_of
from ..vocab.natural import has_words

REQUIRED_COLUMNS = ("scenario_id", "track_id", "caption")
OPTIONAL_COLUMNS = ("annotator", "start_time", "end_time", "split")
SPLITS = ("train", "val", "test")
SPLIT_ALIASES = {"train": "train", "training": "train", "val": "val", "valid": "val",
                 "validation": "val", "dev": "val", "test": "test", "testing": "test"}
MAX_CHARS = 300
MACHINE_PREFIX = "machine:"
FORMAT_VERSION = 1
REJECTED_FILE = "rejected.csv"
SUMMARY_FILE = "captions.json"
NO_WORDS = ("no letter or digit after normalisation (only punctuation, symbols or "
            "invisible characters)")
REPORT_COLUMNS = ("line", "end_line", "reason", "detail", "scenario_id", "track_id", "caption")

REASONS = (
    "malformed CSV", "not UTF-8", "too few fields", "too many fields", "empty",
    "control characters", "too long", "no words", "bad split", "bad time", "unknown scenario",
    "unknown track", "duplicate", "no split",
)


class CaptionError(ValueError):
    """A caption file or captions dataset that cannot be used at all (names the file)."""


@dataclass
class Rejection:
    line: int
    end_line: int
    reason: str
    detail: str
    scenario_id: str = ""
    track_id: str = ""
    caption: str = ""


@dataclass
class ImportResult:
    source_file: str
    format: str
    records: list[dict[str, Any]] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    ignored_columns: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def accepted(self) -> int:
        return len(self.records)

    @property
    def rejected(self) -> int:
        return len(self.rejections)

    @property
    def rows(self) -> int:
        return self.accepted + self.rejected

    @property
    def reasons(self) -> dict[str, int]:
        c = Counter(r.reason for r in self.rejections)
        return {k: c[k] for k in REASONS if c[k]}

    def summary(self) -> dict[str, Any]:
        splits = Counter(r["split"] for r in self.records)
        out = {"rows": self.rows, "accepted": self.accepted, "rejected": self.rejected,
               "reasons": self.reasons,
               "splits": {s: splits[s] for s in SPLITS if splits[s]},
               "machine_written": sum(bool(r["machine_written"]) for r in self.records),
               "ignored_columns": self.ignored_columns}
        out.update(self.extra)
        return out


def default_split(scenario_id: str) -> str:
    """The scene's split, training's rule (:func:`nlcap.splits.split_of`: a hash of the
    scene's split group, so windows of one recording stay together): ``train`` 80 %,
    ``val`` 10 %, ``test`` 10 %; every caption of a scene lands in the split of its scene."""
    return split_of(scenario_id)


# ---------------------------------------------------------------------------- reading
def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CaptionError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise CaptionError(f"{path}: is a directory, expected a CSV file") from None
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8):]
    # Bytes that are not UTF-8 become lone surrogates: the row that holds them is rejected.
    return data.decode("utf-8", errors="surrogateescape")


def iter_records(text: str) -> Iterator[tuple[int, int, list[str] | None, str | None]]:
    """``(first_line, last_line, fields or None, csv error or None)`` per CSV record."""
    reader = csv.reader(io.StringIO(text, newline=""))
    prev = 0
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            yield prev + 1, max(reader.line_num, prev + 1), None, str(e)
        else:
            yield prev + 1, max(reader.line_num, prev + 1), row, None
        prev = reader.line_num


_BAD_BYTE = re.compile("[\udc80-\udcff]")
# Unicode category Cc is exactly U+0000-U+001F and U+007F-U+009F; plus the line separators
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def _bad_bytes(s: str) -> str | None:
    bad = _BAD_BYTE.findall(s)
    if not bad:
        return None
    return " ".join(f"0x{ord(c) - 0xDC00:02x}" for c in bad[:4])


def _control(s: str) -> tuple[int, str] | None:
    m = _CONTROL.search(s)
    return None if m is None else (m.start(), f"U+{ord(m.group()):04X}")


def _clip(s: str, n: int = 80) -> str:
    """For the report: bad bytes and control characters escaped, long text cut."""
    s = s.encode("utf-8", errors="backslashreplace").decode("utf-8")
    s = "".join(f"\\x{ord(c):02x}" if unicodedata.category(c) == "Cc" else c for c in s)
    return s if len(s) <= n else s[: n - 3] + "..."


_TIME = re.compile(r"\+?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def _parse_time(s: str) -> float | None:
    s = s.strip()
    if not s:
        return None
    if not _TIME.fullmatch(s):  # float() also takes "1_0" and non-ASCII digits ("\u0663")
        raise ValueError(s)
    v = float(s)
    if not math.isfinite(v) or v < 0:
        raise ValueError(s)
    return v


def _dup_key(sid: str, tid: str, caption: str) -> tuple[str, str, str]:
    return sid, tid, " ".join(caption.casefold().split())


class _SceneIndex:
    """scenario_id -> row, track ids and agent slots (the slot of each scene agent in
    ``select_agents``, -1 if not selected) of a scene dataset; the first row of an id counts.
    Read from the few columns the selection needs (:meth:`SceneDataset.agent_slots`)."""

    def __init__(self, scenes, max_agents: int):
        self.row: dict[str, int] = {}
        self.tracks: dict[str, list[str]] = {}
        self._slots: dict[str, list[int]] = {}
        for i, (sid, tracks, sel) in enumerate(scenes.agent_slots(max_agents)):
            if sid in self.row:
                continue
            self.row[sid], self.tracks[sid] = i, list(tracks)
            sl = [-1] * len(tracks)
            for slot, agent in enumerate(sel):
                sl[agent] = slot
            self._slots[sid] = sl

    def slots(self, sid: str) -> list[int]:
        return self._slots[sid]


@gc_paused()  # the rows, tokens and rejections it builds hold no cycles
def import_captions(csv_path: str | os.PathLike, scenes=None, *, max_chars: int = MAX_CHARS,
                    max_agents: int = 4) -> ImportResult:
    """Read a caption CSV (schema in annotation/README.md) and join it to ``scenes``.

    ``scenes``: a :class:`nlcap.data.SceneDataset` (or its path); ``None`` skips the join
    (no unknown-scenario/track checks; ``agent_slots`` null).
    """
    path = Path(csv_path)
    if scenes is not None and not hasattr(scenes, "hf"):
        from ..data import load_scenes

        scenes = load_scenes(scenes)
    index = _SceneIndex(scenes, max_agents) if scenes is not None else None
    text = _read_text(path)
    records = iter_records(text)
    res = ImportResult(source_file=path.name, format="csv")
    header = None
    for first, last, row, err in records:
        if err is not None:
            raise CaptionError(f"{path}: line {first}: cannot read the header ({err})")
        if row and any(x.strip() for x in row):
            header = row
            break
    if header is None:
        raise CaptionError(f"{path}: empty file (expected a header with "
                           f"{', '.join(REQUIRED_COLUMNS)})")
    if _bad_bytes("".join(header)):
        raise CaptionError(f"{path}: line {first}: the header is not UTF-8")
    names = [h.strip().lower() for h in header]
    # empty names (a spreadsheet's trailing empty cells) are ignored columns, not duplicates
    dup = sorted({n for n in names if n and names.count(n) > 1})
    if dup:
        raise CaptionError(f"{path}: line {first}: duplicate columns {dup}")
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise CaptionError(f"{path}: line {first}: missing required columns {missing} "
                           f"(header: {names}; required: {list(REQUIRED_COLUMNS)})")
    res.ignored_columns = [n for n in names if n not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
    col = {n: i for i, n in enumerate(names)}
    seen: dict[tuple[str, str, str], int] = {}
    mismatch: list[int] = []  # lines whose CSV split is not their scene's

    for first, last, row, err in records:
        def reject(reason: str, detail: str, sid: str = "", tid: str = "", cap: str = "") -> None:
            res.rejections.append(Rejection(first, last, reason, detail, _clip(sid, 60),
                                            _clip(tid, 60), _clip(cap)))

        if err is not None:
            reject("malformed CSV", err)
            continue
        get = (lambda name, r=row: r[col[name]] if name in col and col[name] < len(r) else "")
        sid_raw, tid_raw, cap_raw = get("scenario_id"), get("track_id"), get("caption")
        bad_field = next(((i, b) for i, v in enumerate(row) if (b := _bad_bytes(v))), None)
        if bad_field:
            i, b = bad_field
            name = names[i] if i < len(names) else f"field {i + 1}"
            reject("not UTF-8", f"{name} has bytes that are not UTF-8 ({b})",
                   sid_raw, tid_raw, cap_raw)
            continue
        if not row or not any(x.strip() for x in row):
            reject("empty", "blank line")
            continue
        if len(row) < len(names):
            reject("too few fields", f"{len(row)} fields, the header has {len(names)}",
                   sid_raw, tid_raw, cap_raw)
            continue
        if len(row) > len(names):
            reject("too many fields", f"{len(row)} fields, the header has {len(names)} "
                   "(quote captions that contain commas)", sid_raw, tid_raw, cap_raw)
            continue
        sid, tid = sid_raw.strip(), tid_raw.strip()
        cap = unicodedata.normalize("NFC", cap_raw.strip())
        empty = [n for n, v in (("scenario_id", sid), ("track_id", tid), ("caption", cap))
                 if not v]
        if empty:
            reject("empty", f"empty {', '.join(empty)}", sid, tid, cap)
            continue
        bad = next(((n, c) for n, v in (("scenario_id", sid), ("track_id", tid),
                                         ("caption", cap)) if (c := _control(v))), None)
        if bad:
            n, (pos, code) = bad
            hint = " (an unclosed quote?)" if code in ("U+000A", "U+000D") else ""
            reject("control characters", f"{code} at character {pos + 1} of {n}{hint}",
                   sid, tid, cap)
            continue
        if len(cap) > max_chars:
            reject("too long", f"{len(cap)} characters > {max_chars}", sid, tid, cap)
            continue
        if not has_words(cap):
            reject("no words", NO_WORDS, sid, tid, cap)
            continue
        split_raw = get("split").strip()
        if split_raw:
            split = SPLIT_ALIASES.get(split_raw.lower())
            if split is None:
                reject("bad split", f"split {split_raw!r} is not one of {list(SPLITS)}",
                       sid, tid, cap)
                continue
        else:
            split = None
        try:
            t0, t1 = _parse_time(get("start_time")), _parse_time(get("end_time"))
        except ValueError:
            reject("bad time", f"start_time {get('start_time')!r} / end_time "
                   f"{get('end_time')!r}: expected seconds >= 0", sid, tid, cap)
            continue
        if t0 is not None and t1 is not None and t0 > t1:
            reject("bad time", f"start_time {t0} > end_time {t1}", sid, tid, cap)
            continue
        agent_index, slot, slots = -1, -1, None
        if index is not None:
            if sid not in index.row:
                reject("unknown scenario", f"no scene {sid!r} in {scenes.path}", sid, tid, cap)
                continue
            tracks = index.tracks[sid]
            if tid not in tracks:
                shown = ", ".join(tracks[:6]) + (", ..." if len(tracks) > 6 else "")
                reject("unknown track", f"scene {sid!r} has no track {tid!r} (tracks: "
                       f"{shown})", sid, tid, cap)
                continue
            agent_index = tracks.index(tid)
            slots = index.slots(sid)
            slot = slots[agent_index]
        key = _dup_key(sid, tid, cap)
        if key in seen:
            reject("duplicate", f"same caption as line {seen[key]}", sid, tid, cap)
            continue
        seen[key] = first
        if index is not None:
            # the scene's split is authoritative (training and evaluation split scenes by it)
            scene_split = default_split(sid)
            if split is not None and split != scene_split:
                mismatch.append(first)
            split = scene_split
        elif split is None:
            split = default_split(sid)
        annotator = get("annotator").strip()
        res.records.append({
            "scenario_id": sid, "track_id": tid, "agent_index": agent_index, "slot": slot,
            "agent_slots": slots, "caption": cap, "annotator": annotator,
            "start_time": t0, "end_time": t1, "split": split, "line": first,
            "source_file": path.name, "machine_written": annotator.startswith(MACHINE_PREFIX),
        })
    if index is not None:
        res.extra["unselected"] = sum(1 for r in res.records if r["slot"] < 0)
        res.extra["scenes_with_captions"] = len({r["scenario_id"] for r in res.records})
        res.extra["max_agents"] = max_agents
        res.extra["split_mismatch"] = len(mismatch)
        res.extra["split_mismatch_lines"] = mismatch[:20]
    return res


# ---------------------------------------------------------------------------- BDD-X
BDDX_CSV = "BDD-X-Annotations_v1.csv"
BDDX_SLOTS = 15


def import_bddx(path: str | os.PathLike, *, max_chars: int = MAX_CHARS) -> ImportResult:
    """The BDD-X textual explanations (Kim et al., ECCV 2018) as captions, without scenes.

    ``path``: the BDD-X folder (``BDD-X-Annotations_v1.csv`` and the ``train.txt`` /
    ``val.txt`` / ``test.txt`` lists of ``<n>_<video id>``, all three or none; UTF-8) or the
    CSV itself. Each filled
    answer slot ``k`` of a video row is one record: caption = action + " " + justification
    (e.g. "The car slows down because the light turned red."), ``scenario_id`` = the video
    id, ``track_id`` = ``ego``, ``start_time`` / ``end_time`` = the answer's seconds in the
    video. Splits come from the lists by video id (videos in none: rejected ``no split``;
    without lists, :func:`default_split`). Blank rows and empty answer slots are not records.
    Record lines are reported as the CSV line of the video row.
    """
    p = Path(path)
    csv_path = p / BDDX_CSV if p.is_dir() else p
    folder = csv_path.parent
    text = _read_text(csv_path)
    lists = {s: folder / f"{s}.txt" for s in SPLITS}
    split_of: dict[str, str] | None = None
    found = [f.name for f in lists.values() if f.is_file()]
    if found and len(found) < len(lists):
        missing = [f.name for f in lists.values() if not f.is_file()]
        raise CaptionError(f"{folder}: split list(s) {', '.join(missing)} missing (found "
                           f"{', '.join(found)}); give all three, or none for the hash split")
    if found:
        split_of = {}
        for s, f in lists.items():
            data = f.read_bytes()
            try:
                names = data.decode("utf-8").split()
            except UnicodeDecodeError as e:
                line = data.count(b"\n", 0, e.start) + 1
                raise CaptionError(f"{f}: line {line}: not UTF-8 (byte "
                                   f"0x{data[e.start]:02x})") from None
            for ln in names:
                split_of[ln.split("_", 1)[-1]] = s
    res = ImportResult(source_file=csv_path.name, format="bddx")
    recs = iter_records(text)
    header = None
    for first, _, row, err in recs:
        if err is None and row:
            header = [h.strip() for h in row]
            break
    if header is None:
        raise CaptionError(f"{csv_path}: empty file")
    col = {n: i for i, n in enumerate(header)}
    need = ["Input.Video"] + [f"Answer.{k}{f}" for k in (1,) for f in
                              ("start", "end", "action", "justification")]
    missing = [n for n in need if n not in col]
    if missing:
        raise CaptionError(f"{csv_path}: not a BDD-X annotation CSV (missing columns {missing})")
    slots = [k for k in range(1, BDDX_SLOTS + 1) if f"Answer.{k}action" in col]
    seen: dict[tuple[str, str, str], str] = {}
    for first, last, row, err in recs:
        if err is not None:
            res.rejections.append(Rejection(first, last, "malformed CSV", err))
            continue
        if not any(x.strip() for x in row):
            continue  # BDD-X has thousands of all-empty rows: not records
        get = (lambda name, r=row: r[col[name]] if name in col and col[name] < len(r) else "")
        video = get("Input.Video").strip().rsplit("/", 1)[-1]
        vid = video.rsplit(".", 1)[0] if "." in video else video
        for k in slots:
            act, why = get(f"Answer.{k}action"), get(f"Answer.{k}justification")
            t0s, t1s = get(f"Answer.{k}start"), get(f"Answer.{k}end")
            if not any(x.strip() for x in (act, why, t0s, t1s)):
                continue
            cap = unicodedata.normalize("NFC", " ".join(x.strip() for x in (act, why)
                                                        if x.strip()))

            def reject(reason: str, detail: str, k=k, cap=cap) -> None:
                res.rejections.append(Rejection(first, last, reason, f"answer {k}: {detail}",
                                                vid, "ego", _clip(cap)))

            b = _bad_bytes(act + why + vid)
            if b:
                reject("not UTF-8", f"bytes that are not UTF-8 ({b})")
                continue
            if len(row) < len(header):
                reject("too few fields", f"{len(row)} fields, the header has {len(header)}")
                continue
            if not vid:
                reject("empty", "no Input.Video")
                continue
            if not cap:
                reject("empty", "empty action and justification")
                continue
            c = _control(cap)
            if c:
                reject("control characters", f"{c[1]} at character {c[0] + 1}")
                continue
            if len(cap) > max_chars:
                reject("too long", f"{len(cap)} characters > {max_chars}")
                continue
            if not has_words(cap):
                reject("no words", NO_WORDS)
                continue
            try:
                t0, t1 = _parse_time(t0s), _parse_time(t1s)
            except ValueError:
                reject("bad time", f"start {t0s!r} / end {t1s!r}")
                continue
            if t0 is not None and t1 is not None and t0 > t1:
                reject("bad time", f"start {t0} > end {t1}")
                continue
            if split_of is not None:
                split = split_of.get(vid)
                if split is None:
                    reject("no split", f"video {vid} is in none of train/val/test.txt")
                    continue
            else:
                split = default_split(vid)
            key = _dup_key(vid, "ego", cap)
            if key in seen:
                reject("duplicate", f"same caption as {seen[key]}")
                continue
            seen[key] = f"line {first} answer {k}"
            res.records.append({
                "scenario_id": vid, "track_id": "ego", "agent_index": -1, "slot": -1,
                "agent_slots": None, "caption": cap, "annotator": "bdd-x", "start_time": t0,
                "end_time": t1, "split": split, "line": first, "source_file": csv_path.name,
                "machine_written": False,
            })
    res.extra["split_lists"] = split_of is not None
    return res


# ---------------------------------------------------------------------------- storage
def _features():
    from datasets import Features, Sequence as Seq, Value

    return Features({
        "scenario_id": Value("string"), "track_id": Value("string"),
        "agent_index": Value("int32"), "slot": Value("int32"),
        "agent_slots": Seq(Value("int32")), "caption": Value("string"),
        "annotator": Value("string"), "start_time": Value("float64"),
        "end_time": Value("float64"), "split": Value("string"), "line": Value("int32"),
        "source_file": Value("string"), "machine_written": Value("bool"),
    })


def write_report(rejections: Iterable[Rejection], path: str | os.PathLike) -> Path:
    """Rejected rows as CSV (:data:`REPORT_COLUMNS`), one per row, in file order."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f)
        w.writerow(REPORT_COLUMNS)
        for r in rejections:
            d = asdict(r)
            w.writerow([d[c] for c in REPORT_COLUMNS])
    os.replace(tmp, p)
    return p


def write_captions(result: ImportResult, out: str | os.PathLike, *, overwrite: bool = False,
                   scenes=None, source_path: str | os.PathLike | None = None) -> dict[str, Any]:
    """Write the accepted captions as a captions dataset at ``out``, atomically.

    Writes to a temporary sibling directory and renames it into place when complete. The
    rejected rows, if any, are written beside the captions as ``rejected.csv``
    (:func:`write_report`'s columns), so that none is lost whatever the caller prints.
    """
    from datasets import Dataset, disable_progress_bars

    disable_progress_bars()
    out = Path(out)
    if result.accepted == 0:
        raise CaptionError(f"{result.source_file}: no caption accepted ({result.rejected} "
                           f"rejected: {result.reasons})")
    if out.exists() and not overwrite:
        raise CaptionError(f"{out} already exists (pass --overwrite to replace it)")
    summary = {"format_version": FORMAT_VERSION, "kind": "nlcap-captions",
               **result.summary(), "source": {"file": result.source_file,
                                              "format": result.format}}
    if source_path is not None and Path(source_path).is_file():
        summary["source"]["sha256"] = hashlib.sha256(Path(source_path).read_bytes()).hexdigest()
    if scenes is not None:
        summary["scenes"] = {"path": str(Path(scenes.path).resolve()),
                             "fingerprint": scenes.summary.get("fingerprint"),
                             "scenes": len(scenes)}
    cols = {k: [r[k] for r in result.records] for k in _features()}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        ds = Dataset.from_dict(cols, features=_features())
        ds.save_to_disk(str(tmp / "final"))
        del ds
        if result.rejections:  # every rejected row stays findable, --report or not
            write_report(result.rejections, tmp / "final" / REJECTED_FILE)
            summary["rejected_rows"] = REJECTED_FILE
        (tmp / "final" / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True))
        if out.exists():
            os.replace(out, tmp / "old")
        os.replace(tmp / "final", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


class CaptionSet:
    """A captions dataset on disk (see the module docstring)."""

    def __init__(self, path: str | os.PathLike):
        from datasets import load_from_disk

        self.path = Path(path)
        sp = self.path / SUMMARY_FILE
        if not sp.is_file():
            raise CaptionError(f"{self.path}: not a captions dataset (no {SUMMARY_FILE}); "
                               "make one with `nlcap captions import`")
        try:
            self.summary: dict[str, Any] = json.loads(sp.read_text())
        except json.JSONDecodeError as e:
            raise CaptionError(f"{sp}: corrupt summary ({e})") from e
        if self.summary.get("format_version") != FORMAT_VERSION:
            raise CaptionError(f"{self.path}: captions format version "
                               f"{self.summary.get('format_version')}, this nlcap reads "
                               f"{FORMAT_VERSION}; import the CSV again")
        self.hf = load_from_disk(str(self.path))

    def __len__(self) -> int:
        return len(self.hf)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for batch in self.hf.iter(batch_size=1024):
            keys = list(batch)
            for i in range(len(batch[keys[0]])):
                yield {k: batch[k][i] for k in keys}

    def texts(self, splits: Sequence[str] | None = ("train",)) -> list[tuple[str, list | None]]:
        """``(caption, agent_slots)`` of the captions in ``splits`` (None: all), by
        :func:`caption_split` (a scene-joined caption is in its scene's split)."""
        if splits is None:
            return list(zip(self.hf["caption"], self.hf["agent_slots"]))
        want = set(check_splits(splits))
        cols = (self.hf[k] for k in ("caption", "agent_slots", "split", "scenario_id"))
        return [(c, s) for c, s, sp, sid in zip(*cols)
                if caption_split(sp, sid, s) in want]


def caption_split(split: str, scenario_id: str, agent_slots) -> str:
    """The split a stored caption belongs to: its scene's (:func:`default_split`, as in
    training) when it was joined to a scene (``agent_slots`` not null), else its own
    ``split``. Captions datasets written before the scene's split was stored may hold the
    CSV's split for joined rows: this gives the scene's all the same."""
    return default_split(scenario_id) if agent_slots is not None else split


def check_splits(splits: Iterable[str]) -> list[str]:
    """Split names (aliases allowed, see :data:`SPLIT_ALIASES`) as train / val / test;
    ``ValueError`` naming any unknown one."""
    out, bad = [], []
    for s in splits:
        c = SPLIT_ALIASES.get(str(s).strip().lower())
        if c is None:
            bad.append(s)
        elif c not in out:
            out.append(c)
    if bad:
        raise ValueError(f"unknown split(s) {bad}: choose from {list(SPLITS)}")
    return out


def load_captions(path: str | os.PathLike) -> CaptionSet:
    return CaptionSet(path)


def tokens_by_scene(captions: CaptionSet | Iterable[dict[str, Any]], vocab, max_len: int = 10,
                    max_per_scene: int = 10, splits: Sequence[str] | None = None,
                    ) -> dict[str, list[tuple[int, list[int]]]]:
    """Per scene, up to ``max_per_scene`` ``(slot, ids)`` pairs, ids = ``<bos> ... <eos>``
    padded to ``max_len``, in caption order; captions of unselected agents are left out.
    ``vocab`` is a :class:`~nlcap.vocab.natural.NaturalVocabulary`."""
    from ..vocab.natural import tokenize_many

    want = None if splits is None else set(check_splits(splits))
    rows = [r for r in captions if r["slot"] >= 0 and (
        want is None or caption_split(r["split"], r["scenario_id"], r["agent_slots"]) in want)]
    toks = tokenize_many([r["caption"] for r in rows], [r["agent_slots"] for r in rows])
    out: dict[str, list[tuple[int, list[int]]]] = {}
    for r, t in zip(rows, toks):
        lst = out.setdefault(r["scenario_id"], [])
        if len(lst) < max_per_scene:
            lst.append((int(r["slot"]), vocab.encode(t, max_len=max_len)))
    return out
