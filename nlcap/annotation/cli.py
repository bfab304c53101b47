"""``nlcap annotate`` and ``nlcap stats``: the synthetic language on a dataset.

``nlcap annotate DIR [--seed S] [--config FILE.json|.yaml] [--workers K] [--json]`` labels
every agent of every scene with :mod:`nlcap.annotation.synthetic` (``--workers`` forked
processes read and label batches of rows) and stores the result with the dataset
(atomically) as the column ``descriptions``: per scene, a list over ALL scene agents (in
``scene.track_ids`` order) of a list of content-token strings (no ``<bos>``/``<eos>``; an
empty list means the agent has no description). The settings, seed and the table below are
recorded in the dataset summary (``nlcap.json``) under ``synthetic``. To feed a model, turn a
row into slot-ordered ids with :func:`nlcap.annotation.synthetic.description_ids`.

``nlcap stats DIR [--json] [--plot FILE.png]`` prints the paper's dataset table from that
column: ``trajectories``, ``with_description``, ``referring_to_agents``, ``avg_tokens`` (per
described trajectory), ``vocab_size`` (the 16 words; specials excluded) and
``token_counts``; plus whether lane tokens could be produced (scenes without a map) and why
agents got no description. ``--plot`` draws the token-frequency bar chart.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ..cli import CommandError, UsageError, dumps_json, nonneg_int, open_dataset, positive_int

COLUMN = "descriptions"
SUMMARY_KEY = "synthetic"
BATCH = 2048


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "annotate", help="label every agent with the synthetic language",
        description="Describe each agent's future with the paper's 16-word synthetic "
                    "language and store it as the dataset column 'descriptions' (per scene, "
                    "one token list per scene agent).")
    p.add_argument("dir", type=Path, help="dataset directory (nlcap simulate / convert)")
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="seed of the random choice among segments starting together "
                        "(default 0)")
    p.add_argument("--config", type=Path, default=None,
                   help="JSON or YAML file overriding SyntheticConfig fields (SI units)")
    p.add_argument("--no-lanes", action="store_true", help="do not produce lane tokens")
    p.add_argument("--workers", type=positive_int, default=1, metavar="K",
                   help="processes that read and label scenes in parallel (POSIX; fewer "
                        "where the dataset holds under 1,024 trajectories a process; the "
                        "output is the same for any value; default 1)")
    p.add_argument("--json", action="store_true", help="print the stats as JSON")
    p.set_defaults(func=cmd_annotate)

    p = sub.add_parser(
        "stats", help="the synthetic-language table of an annotated dataset",
        description="Token statistics of the 'descriptions' column (run nlcap annotate "
                    "first): trajectories, with_description, referring_to_agents, "
                    "avg_tokens, vocab_size, token_counts.")
    p.add_argument("dir", type=Path)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="write the token-frequency bar chart")
    p.set_defaults(func=cmd_stats)


def load_config(path: Path | None, no_lanes: bool = False):
    from .synthetic import SyntheticConfig

    d: dict[str, Any] = {}
    if path is not None:
        try:
            text = path.read_text()
        except OSError as e:
            raise CommandError(f"{path}: cannot read config ({e.strerror})") from None
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml

                d = yaml.safe_load(text) or {}
            else:
                d = json.loads(text)
        except (ValueError, ImportError) as e:
            raise CommandError(f"{path}: not valid {path.suffix.lstrip('.') or 'JSON'}: {e}") \
                from None
        if not isinstance(d, dict):
            raise CommandError(f"{path}: expected a mapping of SyntheticConfig fields")
    if no_lanes:
        d["use_lanes"] = False
    try:
        return SyntheticConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise UsageError(f"{path or '--no-lanes'}: {e}") from None


def cmd_annotate(a: argparse.Namespace) -> int:
    from ..data import DatasetError, add_columns
    from ..scene import SceneError
    from .synthetic import annotate_dataset, description_stats

    cfg = load_config(a.config, a.no_lanes)
    ds = open_dataset(a.dir)
    show = sys.stderr.isatty()

    def progress(done: int) -> None:
        if show:
            print(f"\rannotated {done}/{len(ds)} scenes", end="", file=sys.stderr)

    try:
        ann = annotate_dataset(ds, cfg, seed=a.seed, workers=a.workers, batch=BATCH,
                               progress=progress)
    except (SceneError, DatasetError) as e:  # they name the dataset, the row and the scene
        raise CommandError(f"scene cannot be read: {e}") from None
    if show:
        print(file=sys.stderr)
    descriptions, reasons, has_map = ann.descriptions, ann.reasons, ann.has_map
    stats = description_stats(descriptions, has_map, reasons)
    from datasets import Sequence, Value

    record = {"seed": a.seed, "config": cfg.to_dict(), "column": COLUMN,
              "stats": {k: v for k, v in stats.items() if k != "token_counts"}}
    try:
        add_columns(a.dir, {COLUMN: descriptions},
                    summary_update={SUMMARY_KEY: record},
                    features={COLUMN: Sequence(Sequence(Value("string")))})
    except DatasetError as e:
        raise CommandError(str(e)) from None
    if a.json:
        print(dumps_json(stats, indent=1))
    else:
        print(f"{a.dir}: {stats['trajectories']} trajectories in {stats['scenes']} scenes, "
              f"{stats['with_description']} described (avg {stats['avg_tokens']} tokens), "
              f"{stats['referring_to_agents']} refer to agents; "
              f"{stats['scenes_without_map']} scenes without a map; column '{COLUMN}'")
    return 0


def dataset_stats(path: Path) -> dict[str, Any]:
    """The table of ``nlcap stats`` (checks that the column matches the scenes)."""
    from .synthetic import description_stats

    ds = open_dataset(path)
    if COLUMN not in ds.columns:
        raise CommandError(f"{path}: no '{COLUMN}' column; run `nlcap annotate {path}` first")
    col = ds.column(COLUMN)
    n_agents = ds.column("n_agents")
    for r, (d, n) in enumerate(zip(col, n_agents)):
        if d is None or len(d) != n:
            raise CommandError(f"{path}: row {r}: '{COLUMN}' has "
                               f"{'no list' if d is None else len(d)} entries for {n} agents")
    stats = description_stats(col)
    rec = ds.summary.get(SUMMARY_KEY)
    if isinstance(rec, dict):
        for k in ("scenes_without_map", "trajectories_without_map", "lane_tokens", "reasons"):
            if k in rec.get("stats", {}):
                stats[k] = rec["stats"][k]
        stats["seed"] = rec.get("seed")
    return stats


def plot_token_counts(stats: dict[str, Any], out: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = stats["token_counts"]
    words = list(counts)
    total = max(1, sum(counts.values()))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    ax.bar(range(len(words)), [counts[w] / total for w in words], color="#4477aa")
    ax.set_xticks(range(len(words)))
    ax.set_xticklabels(words, rotation=55, ha="right", fontsize=8)
    ax.set_ylabel("share of tokens")
    ax.set_title(title or f"ground-truth token frequencies ({total} tokens, "
                          f"{stats['with_description']} descriptions)", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=120)
    except OSError as e:
        raise CommandError(f"{out}: cannot write the plot ({e.strerror})") from None
    finally:
        plt.close(fig)
    return out


def cmd_stats(a: argparse.Namespace) -> int:
    if a.plot is not None and a.plot.suffix.lower() != ".png":
        raise UsageError(f"--plot {a.plot}: expected a .png file name")
    stats = dataset_stats(a.dir)
    if a.plot is not None:
        plot_token_counts(stats, a.plot, f"{a.dir.name}: ground-truth token frequencies")
    if a.json:
        print(dumps_json(stats, indent=1))
        return 0
    for k in ("scenes", "trajectories", "with_description", "referring_to_agents",
              "avg_tokens", "vocab_size"):
        print(f"{k:22s} {stats[k]}")
    if "scenes_without_map" in stats:
        print(f"{'scenes_without_map':22s} {stats['scenes_without_map']} "
              f"(lane tokens {stats.get('lane_tokens', '?')})")
    print("token_counts:")
    for w, n in stats["token_counts"].items():
        print(f"  {w:16s} {n}")
    if a.plot is not None:
        print(f"plot: {a.plot}")
    return 0
