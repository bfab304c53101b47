"""The train / val / test split: deterministic, by a hash of each scene's split group.

Training, evaluation and the caption import (every caption lands in its scene's split) all
use :func:`split_of`; it needs no dataset, only the scenario id, so a scene's split never
depends on which other scenes a dataset holds.
"""

from __future__ import annotations

import hashlib
import re

SPLITS = ("train", "val", "test")

#: a SUMO window's id: ``sumo-s{seed}-c{chunk}-v{vehicle}-t{start}`` (nlcap.sources.sumo)
_SUMO_WINDOW = re.compile(r"^(sumo-s\d+-c\d+)-v.+-t\d+$")


def split_group(scenario_id: str) -> str:
    """The unit that the split keeps whole: scenes cut from one recording overlap in time
    and share agents, so a window-level split would put one vehicle's same seconds in train
    and test. A SUMO window (``sumo-s1-c0003-v12-t1050``) belongs to its simulation chunk
    (``sumo-s1-c0003``: one network, one run of traffic); a window that a reader cut from a
    longer log (``LOG@STEP``, :func:`nlcap.sources.common.make_scenes` with a stride) to its
    log; any other scene (an Argoverse or Waymo scenario) is a group of its own."""
    m = _SUMO_WINDOW.match(scenario_id)
    if m:
        return m.group(1)
    if "@" in scenario_id:
        return scenario_id.rsplit("@", 1)[0]
    return scenario_id


def split_of(scenario_id: str) -> str:
    """Deterministic 80 / 10 / 10 split by a hash of the scenario's :func:`split_group`
    (80 / 10 / 10 of the groups, so of the scenes only on average)."""
    return _group_split(split_group(scenario_id))


def _group_split(group: str) -> str:
    h = int.from_bytes(hashlib.sha256(group.encode()).digest()[:8], "little") / 2**64
    return "train" if h < 0.8 else ("val" if h < 0.9 else "test")
