"""How many test windows share a vehicle's seconds with a training window, per split rule.

    python bench/split_leak.py [--data DIR | --scenes 1500 --seed 11] [--json]

SUMO windows of one simulation chunk overlap in time (50-step windows, candidate starts 5
steps apart) and share vehicles. For each test window, this counts whether a training window
of the same chunk starts fewer than a window's length of steps away and shares a vehicle
(``leaked``), and whether that shared vehicle is the test window's focal one
(``leaked_focal``). Two rules: ``window`` hashes each window's id (nlcap's split until
2026-12-21), ``group`` hashes the split group (:func:`nlcap.splits.split_of`, the chunk).
Without ``--data`` it simulates ``--scenes`` scenes at the default settings (not timed).
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

WINDOW = re.compile(r"^(sumo-s\d+-c\d+)-v.+-t(\d+)$")


def window_rule(sid: str) -> str:
    h = int.from_bytes(hashlib.sha256(sid.encode()).digest()[:8], "little") / 2**64
    return "train" if h < 0.8 else ("val" if h < 0.9 else "test")


def count(scenes, rule) -> dict[str, int]:
    wins = []
    for s in scenes:
        m = WINDOW.match(s.scenario_id)
        if m is None:
            raise ValueError(f"scene {s.scenario_id!r} is not a SUMO window (sumo-s*-c*-v*-t*)")
        wins.append((s.scenario_id, m.group(1), int(m.group(2)), set(s.track_ids),
                     s.track_ids[s.focal], s.n_steps))
    by_chunk = collections.defaultdict(list)
    for w in wins:
        by_chunk[w[1]].append(w)
    splits = collections.Counter(rule(w[0]) for w in wins)
    leaked = focal = n_test = 0
    for sid, chunk, t, veh, foc, steps in wins:
        if rule(sid) != "test":
            continue
        n_test += 1
        hit = [b for b in by_chunk[chunk] if rule(b[0]) == "train" and abs(b[2] - t) < steps
               and veh & b[3]]
        leaked += bool(hit)
        focal += any(foc in b[3] for b in hit)
    return {"train": splits["train"], "val": splits["val"], "test": n_test,
            "leaked": leaked, "leaked_focal": focal, "chunks": len(by_chunk)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path)
    p.add_argument("--scenes", type=int, default=1500)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from nlcap.splits import split_of

    if a.data is not None:
        from nlcap.data import load_scenes

        scenes = list(load_scenes(a.data))
    else:
        from nlcap.sources.sumo import SimConfig, simulate

        scenes = list(simulate(SimConfig(scenes=a.scenes, seed=a.seed, workers=2)))
    res = {"window": count(scenes, window_rule), "group": count(scenes, split_of)}
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        print("| rule | train / val / test windows | test windows sharing a vehicle's steps "
              "with a train window | ... the focal vehicle |")
        print("|---|---|---|---|")
        for k, r in res.items():
            print(f"| {k} | {r['train']} / {r['val']} / {r['test']} | {r['leaked']} | "
                  f"{r['leaked_focal']} |")
        print(f"({res['group']['chunks']} chunks)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
