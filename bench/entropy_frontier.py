"""Spread against coverage: each model's entropy and minFDE@3s as its latent noise is scaled.

A model's samples can be made tighter (lower entropy) by shrinking its latent noise, at the
cost of coverage (higher min-of-N error), and wider the other way; so one (entropy, minFDE)
point per model does not say which model is better when one wins on each. This bench
evaluates every run at several noise scales (``nlcap evaluate --noise-scale S``, the same
protocol, split and seed as the table; 1 is the model as trained) and prints

- the curves: per run and scale, minFDE@3s, minADE@3s, ``entropy`` (the table's: for a
  language model conditional on its most likely sentence), ``entropy_joint`` (the N
  samples that minFDE scores, each decoded from its own sampled sentence; for a plain
  decoder the same samples as ``entropy``) and the KDE NLL of the ground truth;
- matched comparisons, per group (one seed's runs): the language model's minFDE@3s
  interpolated (linearly between neighbouring scales) at each baseline's entropy as
  trained, for both entropies; and the language model's entropy at the baseline's
  minFDE@3s. "outside" means the sweep's scales do not reach that value.

Usage::

    python bench/entropy_frontier.py --data data/big_fam \\
        --group s0 ours=runs/tf/ours_tf09 lstm=runs/fam/lstm mha=runs/fam/mha \\
        [--group s1 ...] [--scales 0,0.5,0.75,1,1.25] [--jobs 2] [--max-scenes N] [--json]

The first name=run of each group is the language model (``--language`` picks another).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

KEYS = ("minFDE@3s", "minADE@3s", "entropy", "entropy_joint", "kde_nll")


def _evaluate(job: tuple[str, str, str, list[float], int | None, int, str]) -> list[dict]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from nlcap.data import load_scenes
    from nlcap.evaluate import evaluate
    from nlcap.model import NlcapModel

    label, run, data, scales, max_scenes, seed, split = job
    p = Path(run)
    model = NlcapModel.from_pretrained(p / "checkpoint" if (p / "checkpoint").is_dir() else p)
    ds = load_scenes(data)
    rows = []
    for s in scales:
        t = time.perf_counter()
        r = evaluate(ds, model, split=split, seed=seed, max_scenes=max_scenes, noise_scale=s)
        row = {"run": label, "model": r["model"], "noise_scale": s,
               "seconds": round(time.perf_counter() - t, 1)}
        row.update({k: r.get(k) for k in KEYS})
        if row["entropy_joint"] is None:  # a plain decoder: minFDE's own samples
            row["entropy_joint"] = row["entropy"]
        rows.append(row)
        print(f"{label} noise scale {s:g}: minFDE@3s {row['minFDE@3s']:.3f}, entropy "
              f"{row['entropy']:.3f} ({row['seconds']} s)", file=sys.stderr, flush=True)
    return rows


def _interp(xs: list[float], ys: list[float], x: float) -> float | None:
    """y at x on the piecewise-linear curve through (xs, ys) in the order given (the scales'),
    at the first segment that brackets x; None if none does."""
    for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
        if min(x0, x1) <= x <= max(x0, x1):
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return None


def matched(rows: list[dict], language: str, baselines: list[str]) -> list[dict]:
    curve = sorted((r for r in rows if r["run"] == language), key=lambda r: r["noise_scale"])
    out = []
    for b in baselines:
        base = [r for r in rows if r["run"] == b and r["noise_scale"] == 1.0]
        if not base:
            continue
        bb = base[0]
        m = {"baseline": b, "baseline_minFDE@3s": bb["minFDE@3s"]}
        for ent in ("entropy", "entropy_joint"):
            m[f"baseline_{ent}"] = bb[ent]
            m[f"language_minFDE@3s_at_baseline_{ent}"] = _interp(
                [r[ent] for r in curve], [r["minFDE@3s"] for r in curve], bb[ent])
            m[f"language_{ent}_at_baseline_minFDE@3s"] = _interp(
                [r["minFDE@3s"] for r in curve], [r[ent] for r in curve], bb["minFDE@3s"])
            m[f"minFDE@3s_gap_over_shared_{ent}"] = _gap(
                curve, sorted((r for r in rows if r["run"] == b), key=lambda r: r["noise_scale"]),
                ent)
        out.append(m)
    return out


def _gap(lang: list[dict], base: list[dict], ent: str, points: int = 101) -> dict | None:
    """The baseline's minFDE@3s minus the language model's, both read off their curves at
    the same entropy, over the range of entropies that both sweeps reach: its min and max
    (positive: the language model is better there), and the range. None without overlap."""
    le, be = [r[ent] for r in lang], [r[ent] for r in base]
    lo, hi = max(min(le), min(be)), min(max(le), max(be))
    if lo > hi:
        return None
    gaps = []
    for k in range(points):
        e = hi if k == points - 1 else lo + (hi - lo) * k / (points - 1)
        fb = _interp(be, [r["minFDE@3s"] for r in base], e)
        fl = _interp(le, [r["minFDE@3s"] for r in lang], e)
        gaps.append(fb - fl)
    return {"min": min(gaps), "max": max(gaps), "entropy_range": [lo, hi]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data")
    ap.add_argument("--from-json", metavar="FILE",
                    help="print the tables again from an earlier --json output (no evaluation)")
    ap.add_argument("--group", nargs="+", action="append",
                    metavar="LABEL name=RUN", help="a label, then name=run pairs")
    ap.add_argument("--language", help="name of the language model in each group "
                                       "(default: the group's first)")
    ap.add_argument("--scales", default="0,0.5,0.75,1,1.25")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    ap.add_argument("--max-scenes", type=int)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.from_json:
        res = json.loads(Path(a.from_json).read_text())
        labels: dict[str, list[str]] = {}
        for r in res["rows"]:
            g, n = r["run"].split(":", 1)
            if n not in labels.setdefault(g, []):
                labels[g].append(n)
        res["matched"] = {g: matched(res["rows"], f"{g}:{a.language or ns[0]}",
                                     [f"{g}:{n}" for n in ns if n != (a.language or ns[0])])
                          for g, ns in labels.items()}
        return _print(res, a.json)
    if not a.group or not a.data:
        ap.error("--data and --group are required (or --from-json)")
    scales = [float(x) for x in a.scales.split(",")]
    if 1.0 not in scales:
        ap.error("--scales must include 1 (the models as trained)")
    groups = []
    for g in a.group:
        if len(g) < 3 or any("=" not in x for x in g[1:]):
            ap.error(f"--group {' '.join(g)}: want LABEL name=RUN name=RUN ...")
        pairs = [x.split("=", 1) for x in g[1:]]
        names = [n for n, _ in pairs]
        lang = a.language or names[0]
        if lang not in names:
            ap.error(f"--group {g[0]}: no run named {lang!r}")
        for _, run in pairs:
            if not Path(run).exists():
                ap.error(f"--group {g[0]}: {run}: no such run")
        groups.append((g[0], pairs, lang))
    jobs = [(f"{label}:{n}", run, a.data, scales, a.max_scenes, a.seed, a.split)
            for label, pairs, _ in groups for n, run in pairs]
    t = time.perf_counter()
    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs) as ex:
            results = list(ex.map(_evaluate, jobs))
    else:
        results = [_evaluate(j) for j in jobs]
    rows = [r for rs in results for r in rs]
    comps = {label: matched(rows, f"{label}:{lang}", [f"{label}:{n}" for n, _ in pairs
                                                       if n != lang])
             for label, pairs, lang in groups}
    res = {"data": a.data, "split": a.split, "seed": a.seed, "scales": scales, "rows": rows,
           "matched": comps,
           "seconds": round(time.perf_counter() - t, 1),
           "entropy_units": "nats (kde mode)", "minFDE_units": "m, best of 6, independent"}
    return _print(res, a.json)


def _print(res: dict, as_json: bool) -> int:
    rows, comps = res["rows"], res["matched"]
    if as_json:
        print(json.dumps(res, indent=1))
        return 0
    f = lambda v, p=3: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
    print("| run | model | noise scale | minFDE@3s | minADE@3s | entropy | entropy_joint | "
          "kde_nll |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['model']} | {r['noise_scale']:g} | {f(r['minFDE@3s'])} | "
              f"{f(r['minADE@3s'])} | {f(r['entropy'])} | {f(r['entropy_joint'])} | "
              f"{f(r['kde_nll'])} |")
    print()
    print("| group | baseline | its minFDE@3s / entropy / entropy_joint | language model's "
          "minFDE@3s at that entropy / entropy_joint | its entropy / entropy_joint at that "
          "minFDE@3s | baseline minus language minFDE@3s at equal entropy / entropy_joint, "
          "min to max over the shared range |")
    print("|---|---|---|---|---|---|")
    for label, ms in comps.items():
        for m in ms:
            o = lambda v: "outside" if v is None else f"{v:.3f}"  # noqa: E731
            print(f"| {label} | {m['baseline'].split(':', 1)[1]} | "
                  f"{f(m['baseline_minFDE@3s'])} / {f(m['baseline_entropy'])} / "
                  f"{f(m['baseline_entropy_joint'])} | "
                  f"{o(m['language_minFDE@3s_at_baseline_entropy'])} / "
                  f"{o(m['language_minFDE@3s_at_baseline_entropy_joint'])} | "
                  f"{o(m['language_entropy_at_baseline_minFDE@3s'])} / "
                  f"{o(m['language_entropy_joint_at_baseline_minFDE@3s'])} | "
                  f"{_span(m['minFDE@3s_gap_over_shared_entropy'])} / "
                  f"{_span(m['minFDE@3s_gap_over_shared_entropy_joint'])} |")
    print(f"\n({res['seconds']} s; entropy {res['entropy_units']}; minFDE "
          f"{res['minFDE_units']}; seed {res['seed']})", file=sys.stderr)
    return 0


def _span(g: dict | None) -> str:
    return "no overlap" if g is None else f"{g['min']:+.2f} to {g['max']:+.2f}"



if __name__ == "__main__":
    sys.exit(main())
