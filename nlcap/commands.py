"""Core subcommands: ``simulate``, ``info`` and ``demo``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .cli import CommandError, UsageError, dumps_json, nonneg_int, open_dataset, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate scenes with SUMO into an Arrow dataset",
                       description="Simulate traffic with Eclipse SUMO and cut it into "
                                   "2 s + 3 s scenes (the embedded default dataset).")
    p.add_argument("--scenes", type=positive_int, required=True, help="number of scenes")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output dataset directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="simulations run in parallel (output is the same for any value)")
    p.add_argument("--net-kinds", default="grid,arterial,spider,random",
                   help="comma-separated network kinds to draw from")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("info", help="summary of a dataset",
                       description="Print a dataset's summary: scenes, agents, dt, horizon, "
                                   "lanes, sources and the content fingerprint.")
    p.add_argument("dir", type=Path)
    p.add_argument("--json", action="store_true")
    p.add_argument("--verify", action="store_true", help="recompute the fingerprint")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("demo", help="the main job on the embedded default",
                       description="The main job on the embedded default: simulate SUMO "
                                   "scenes, label them with the synthetic language, write and "
                                   "import English captions, build the natural vocabulary, "
                                   "train the language-based predictor with each vocabulary "
                                   "and the LSTM baseline, print their table beside constant "
                                   "velocity, and sample sentences and trajectories for a "
                                   "test scene (with an edited description).")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder")
    p.add_argument("--scenes", type=positive_int, default=1500)
    p.add_argument("--epochs", type=positive_int, default=10)
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--workers", type=positive_int, default=2,
                   help="processes that simulate and annotate (default 2)")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bars")
    p.set_defaults(func=cmd_demo)


def _simulate(out: Path, scenes: int, seed: int, workers: int, overwrite: bool,
              net_kinds: str = "grid,arterial,spider,random", progress: bool = True) -> dict:
    from .data import DatasetError
    from .sources.sumo import NET_KINDS, SimConfig, SumoError, simulate_dataset

    kinds = tuple(k.strip() for k in net_kinds.split(",") if k.strip())
    bad = sorted(set(kinds) - set(NET_KINDS))
    if bad or not kinds:
        raise UsageError(f"unknown --net-kinds {bad}; choose from {', '.join(NET_KINDS)}")
    if out.exists() and not overwrite:
        raise CommandError(f"{out} already exists (pass --overwrite to replace it)")
    cfg = SimConfig(scenes=scenes, seed=seed, workers=workers, net_kinds=kinds)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=scenes, desc="simulate", unit="scene", file=sys.stderr,
                   disable=not sys.stderr.isatty())
    t = time.perf_counter()
    try:
        summary = simulate_dataset(cfg, out, overwrite=overwrite,
                                   progress=bar.update if bar else None)
    except (SumoError, DatasetError) as e:
        raise CommandError(str(e)) from None
    finally:
        if bar:
            bar.close()
    summary["seconds"] = round(time.perf_counter() - t, 2)
    return summary


def _brief(summary: dict) -> dict:
    keys = ("scenes", "agents", "dt", "n_past", "n_future", "lanes", "sources", "fingerprint")
    out = {k: summary[k] for k in keys}
    if "window_kinds" in summary:
        n = max(1, summary["scenes"])
        out["window_kinds"] = summary["window_kinds"]
        out["trivial_share"] = round(summary["window_kinds"].get("trivial", 0) / n, 3)
    return out


def cmd_simulate(a: argparse.Namespace) -> int:
    s = _simulate(a.out, a.scenes, a.seed, a.workers, a.overwrite, a.net_kinds,
                  progress=not a.no_progress)
    b = _brief(s)
    b["seconds"] = s["seconds"]
    if a.json:
        print(dumps_json(b, indent=1))
    else:
        print(f"wrote {b['scenes']} scenes ({b['agents']} agents) to {a.out} in "
              f"{s['seconds']:.1f} s; window kinds {b['window_kinds']} "
              f"(trivial share {b['trivial_share']:.0%})")
    return 0


def cmd_info(a: argparse.Namespace) -> int:
    ds = open_dataset(a.dir)
    info = ds.info()
    if a.verify:
        from .data import DatasetError

        try:
            ds.verify()
        except DatasetError as e:
            raise CommandError(str(e)) from None
        info["verified"] = True
    if a.json:
        print(dumps_json(info, indent=1))
    else:
        for k, v in info.items():
            print(f"{k:12s} {v}")
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    import shutil

    from .cli import main as nlcap
    from .viz import plot_scenes

    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    data, run, run_nat, run_lstm = out / "sumo", out / "run", out / "run_natural", out / "run_lstm"
    csv, caps, vocab = out / "captions.csv", out / "captions", out / "vocab"
    seed = str(a.seed)
    t0 = time.perf_counter()
    n_steps = 9

    def step(k: int, text: str) -> None:
        print(f"[{k}/{n_steps} {time.perf_counter() - t0:5.0f} s] {text}", flush=True)

    def fresh(p: Path) -> Path:
        if p.exists():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        return p

    progress = [] if a.progress else ["--no-progress"]
    step(1, f"simulate {a.scenes} scenes with SUMO (seed {a.seed}) -> {data}")
    s = _simulate(data, a.scenes, a.seed, a.workers, overwrite=True, progress=a.progress)
    print(dumps_json(_brief(s)))
    ds = open_dataset(data)
    _demo_needs_train_and_test(ds, a.scenes, a.seed)
    kinds = _scene_kinds(ds)
    picks, seen = [], set()
    for i, k in enumerate(kinds):
        if k not in seen:
            seen.add(k)
            picks.append(i)
        if len(picks) == 4:
            break
    png = plot_scenes([ds[i] for i in picks], out / "scenes.png",
                      titles=[f"{ds[i].scenario_id} [{kinds[i]}]" for i in picks])
    print(f"wrote {png} (lanes grey, past solid, future dashed)")
    step(2, "label every agent's future with the synthetic language -> column 'descriptions'")
    _ok(nlcap(["annotate", str(data), "--seed", seed, "--workers", str(a.workers)]))
    step(3, f"write English captions (machine-written from SUMO's record, 2 per agent) and "
            f"import them -> {caps}")
    _ok(nlcap(["captions", "write", str(data), "--out", str(fresh(csv)), "--seed", seed,
               "--per-agent", "2"]))
    _ok(nlcap(["captions", "import", str(csv), "--scenes", str(data), "--out", str(fresh(caps))]))
    step(4, f"build the natural vocabulary (spaCy tokens, GloVe 6B 50-d) -> {vocab}")
    _ok(nlcap(["vocab", "build", "--captions", str(caps), "--out", str(fresh(vocab))]))
    step(5, f"train the language-based predictor, synthetic vocabulary ({a.epochs} epochs) "
            f"-> {run}")
    _ok(nlcap(["train", "--data", str(data), "--vocab", "synthetic", "--epochs", str(a.epochs),
               "--seed", seed, "--out", str(fresh(run)), *progress]))
    step(6, f"train it with the natural vocabulary ({a.epochs} epochs) -> {run_nat}")
    _ok(nlcap(["train", "--data", str(data), "--vocab", "natural", "--captions", str(caps),
               "--vocab-dir", str(vocab), "--epochs", str(a.epochs), "--seed", seed,
               "--out", str(fresh(run_nat)), *progress]))
    step(7, f"train the plain LSTM decoder baseline ({a.epochs} epochs) -> {run_lstm}")
    _ok(nlcap(["train", "--data", str(data), "--decoder", "lstm", "--epochs", str(a.epochs),
               "--seed", seed, "--out", str(fresh(run_lstm)), *progress]))
    step(8, "evaluate on the test split")
    ds = open_dataset(data)  # again: annotate added the descriptions column
    rows = _demo_table(ds, run, run_nat, run_lstm, str(caps), a.seed)
    from .train import split_indices

    test = split_indices(ds)["test"]
    jt = [i for i in test if kinds[i] == "junction"] or test
    i = jt[0]
    step(9, f"sample sentences and trajectories for test scene {i} -> "
            f"{out / 'sample_synthetic.png'}, {out / 'sample_natural.png'}")
    for r, name in ((run, "synthetic"), (run_nat, "natural")):
        print(f"{name} vocabulary:")
        _ok(nlcap(["sample", str(r), "--data", str(data), "--index", str(i), "-n", "6",
                   "--seed", seed, "--plot", str(out / f"sample_{name}.png")]))
    print("edit the words: the same scene with the description 'SlowDown Stop'")
    _ok(nlcap(["sample", str(run), "--data", str(data), "--index", str(i), "-n", "3",
               "--seed", seed, "--description", "SlowDown Stop",
               "--plot", str(out / "sample_edited.png")]))
    (out / "table.json").write_text(dumps_json({"rows": rows}, indent=1))
    print(f"done in {time.perf_counter() - t0:.0f} s; outputs in {out}/ (table.json, *.png, "
          f"run folders)")
    return 0


def _demo_needs_train_and_test(ds, scenes: int, seed: int) -> None:
    """The split keeps each simulation chunk whole (nlcap.splits): a few chunks can leave
    the training or the test split empty, and the demo needs both."""
    from .splits import split_group
    from .train import split_indices

    n = {k: len(v) for k, v in split_indices(ds).items()}
    if n["train"] and n["test"]:
        return
    chunks = len({split_group(x) for x in ds.column("scenario_id")})
    raise CommandError(
        f"{scenes} scenes at seed {seed} are {chunks} simulation chunk(s), and the split keeps "
        f"a chunk whole: train {n['train']} / val {n['val']} / test {n['test']} scenes; the "
        "demo needs training and test scenes: pass more --scenes (the default 1500 makes 13 "
        "chunks) or another --seed (e.g. --scenes 240 --seed 10: two chunks, one of each)")


def _demo_table(ds, run: Path, run_nat: Path, run_lstm: Path, captions: str, seed: int
                ) -> list[dict]:
    from .evaluate import evaluate, evaluate_run, format_table
    from .run_cli import _quiet_transformers

    _quiet_transformers()
    rows = [evaluate(ds, None, seed=seed), evaluate_run(str(run_lstm), ds, seed=seed)]
    syn = evaluate_run(str(run), ds, seed=seed)
    nat = evaluate_run(str(run_nat), ds, seed=seed, captions=captions)
    syn["model"], nat["model"] = "ours synthetic", "ours natural"
    rows += [syn, nat]
    print(format_table(rows))
    print(f"(per-agent best of 6, {syn['convention']} minima; {syn['agents']} agents of "
          f"{syn['scenes']} test scenes; entropy {syn['entropy_mode']} in "
          f"{syn['entropy_units']}; token recall: most likely sentence, @6: best of 6 samples)")
    print(f"natural vocabulary: BLEU {nat['bleu']:.2f} ({nat['bleu_signature']}), "
          f"content-word recall {nat['content_word_recall']:.3f}")
    return rows


def _ok(rc: int) -> None:
    if rc:
        raise CommandError(f"a step of the demo failed (exit {rc}); see the message above")


def _scene_kinds(ds) -> list[str]:
    """The window kind of each simulated scene, as the simulator classified it."""
    return [json.loads(m)["sumo"]["window_kind"] for m in ds.column("meta")]
