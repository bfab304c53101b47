"""Subcommands ``train``, ``evaluate``, ``table``, ``sample`` and ``predict``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .cli import (CommandError, UsageError, dumps_json, open_dataset, positive_float,
                  positive_int)
from .metrics import MISS_THRESHOLD_M

TABLE_ROWS = (("lstm", {"decoder": "lstm"}), ("mha", {"decoder": "mha"}),
              ("ours_no_attention", {"no_attention": True}),
              ("ours_no_agent_attention", {"no_agent_attention": True}), ("ours", {}))


def add_train_args(p: argparse.ArgumentParser) -> None:
    """The flags of `nlcap train` (shared with `python -m nlcap.train` / torchrun)."""
    p.add_argument("--data", required=True, help="dataset directory (nlcap simulate/convert)")
    p.add_argument("--val-data", help="validate on this dataset (all its scenes) instead of "
                                      "--data's val split")
    p.add_argument("--vocab", choices=["synthetic", "natural"], default="synthetic")
    p.add_argument("--captions", help="captions dataset for --vocab natural")
    p.add_argument("--vocab-dir", help="natural vocabulary folder (nlcap vocab build)")
    p.add_argument("--decoder", choices=["ours", "lstm", "mha"], default="ours")
    p.add_argument("--no-attention", action="store_true")
    p.add_argument("--no-agent-attention", action="store_true")
    p.add_argument("--epochs", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--max-train-scenes", type=int)
    p.add_argument("--no-gan", action="store_true")
    p.add_argument("--config", help="YAML file with any TrainConfig settings")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")



def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a model", description="Train an nlcap model "
                       "(Adam 1e-3, batch 32, min-of-6 ADE + caption CE + GAN).")
    add_train_args(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a run on a dataset split")
    p.add_argument("run", help="run folder (or checkpoint folder); 'cv' = constant velocity")
    p.add_argument("--data", required=True)
    p.add_argument("--captions")
    p.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-n", "--n-samples", type=positive_int, default=6)
    p.add_argument("--entropy-mode", choices=["kde", "paper"], default="kde")
    p.add_argument("--noise-scale", type=float, default=1.0,
                   help="multiply the latent noise (1: the model as trained; 0: its mean); "
                        "see bench/entropy_frontier.py")
    p.add_argument("--miss-threshold", type=positive_float, default=MISS_THRESHOLD_M,
                   metavar="M",
                   help="MR@1s / MR@3s: agents whose best endpoint is more than M metres off "
                        "(Argoverse's miss rate: 2)")
    p.add_argument("--max-scenes", type=int)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("table", help="train and evaluate the paper's table rows")
    p.add_argument("--data", required=True)
    p.add_argument("--out", default="runs/table")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="2 epochs, at most 400 training scenes")
    p.add_argument("--config", help="YAML file with TrainConfig settings for every row")
    p.add_argument("--jobs", type=int, default=1,
                   help="rows trained at once, each in its own process with --threads threads "
                        "(default 1)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("sample", help="sample sentences and trajectories for one scene")
    p.add_argument("run")
    p.add_argument("--data", required=True)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--scene", help="scenario id")
    g.add_argument("--index", type=int, help="scene index in the dataset")
    p.add_argument("-n", type=positive_int, default=6, help="number of samples")
    p.add_argument("--description",
                   help="words for the focal agent, e.g. 'SlowDown TurnLeft' (synthetic) or "
                        "'The car slows down behind agent 2.' (natural: the vocabulary's "
                        "tokenizer reads it, 'agent K' is the scene's K-th agent); '' is the "
                        "empty description")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", help="PNG file")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("predict", help="write world-frame predictions of a split (parquet)",
                       description="Predict every scene of a split and write one row per "
                       "(scene, agent, sample) in the dataset's world frame: the Argoverse 2 "
                       "challenge's columns (scenario_id, track_id, probability, "
                       "predicted_trajectory_x/y), plus sample, focal, sentence "
                       "(--format nlcap). See nlcap/export.py.")
    p.add_argument("run", help="run folder (or checkpoint folder)")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    p.add_argument("-n", "--n-samples", type=positive_int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["nlcap", "av2"], default="nlcap",
                   help="av2: the five challenge columns only (the model must predict 60 steps "
                        "at 0.1 s)")
    p.add_argument("--batch-size", type=positive_int, default=64)
    p.add_argument("--max-scenes", type=positive_int)
    p.add_argument("--out", required=True, help="parquet file to write")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_predict)


def cmd_train(a: argparse.Namespace) -> int:
    from .train import config_from_args, train

    try:
        cfg = config_from_args(a)
        cfg.validate()
    except ValueError as e:
        raise UsageError(str(e)) from None
    open_dataset(cfg.data)
    t = time.perf_counter()
    try:
        state = train(cfg, resume=a.resume)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        raise CommandError(str(e)) from None
    print(dumps_json({"run": cfg.out, "epochs": state["epoch"],
                      "seconds": round(time.perf_counter() - t, 1),
                      "last": state["history"][-1] if state["history"] else None}))
    return 0


def _quiet_transformers() -> None:
    from transformers.utils import logging as tl

    tl.disable_progress_bar()
    tl.set_verbosity_error()


def cmd_evaluate(a: argparse.Namespace) -> int:
    from .evaluate import evaluate, evaluate_run

    _quiet_transformers()
    ds = open_dataset(a.data)
    kw = dict(split=a.split, seed=a.seed, n_samples=a.n_samples, captions=a.captions,
              max_scenes=a.max_scenes, entropy_mode=a.entropy_mode,
              noise_scale=a.noise_scale, miss_threshold=a.miss_threshold)
    try:
        res = evaluate(ds, None, **kw) if a.run == "cv" else evaluate_run(a.run, ds, **kw)
    except (ValueError, FileNotFoundError) as e:
        raise CommandError(str(e)) from None
    print(dumps_json(res, indent=1) if a.json else _pretty(res))
    return 0


def _pretty(res: dict) -> str:
    """One line per figure; the per-token breakdowns (dicts of dicts) are left to --json."""
    lines, left = [], []
    for k, v in res.items():
        if isinstance(v, dict) and any(isinstance(x, dict) for x in v.values()):
            left.append(k)
        elif isinstance(v, float):
            lines.append(f"{k:24s} {v:.4f}")
        else:
            lines.append(f"{k:24s} {v}")
    if left:
        lines.append(f"(with --json also: {', '.join(left)})")
    return "\n".join(lines)


#: relative training cost of the table's rows (order of submission with --jobs)
_ROW_COST = {"ours": 5, "ours_no_agent_attention": 4, "ours_no_attention": 3, "mha": 2, "lstm": 1}


def _table_row(name: str, cfg_dict: dict, data: str, seed: int, threads: int | None) -> dict:
    """Train (or resume) one row of the table and evaluate it (runs in a worker process)."""
    from .cli import _set_threads
    from .evaluate import evaluate_run
    from .train import TrainConfig, train

    _set_threads(threads)
    from .alloc import keep_freed_memory

    keep_freed_memory()  # as the nlcap command does (a spawned worker does not inherit it)
    _quiet_transformers()
    cfg = TrainConfig(**cfg_dict)
    out = Path(cfg.out)
    try:
        train(cfg, resume=out.exists())
        return evaluate_run(str(out), open_dataset(data), seed=seed)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        raise ValueError(f"row {name} ({out}): {e}") from None


def cmd_table(a: argparse.Namespace) -> int:
    import dataclasses

    from .evaluate import evaluate, format_table
    from .train import TrainConfig

    _quiet_transformers()
    ds = open_dataset(a.data)
    if a.jobs < 1:
        raise UsageError(f"--jobs must be positive, got {a.jobs}")
    epochs = 2 if a.quick else a.epochs
    cap = 400 if a.quick else None
    cfgs = {}
    for name, over in TABLE_ROWS:
        kw = dict(data=a.data, out=str(Path(a.out) / name), epochs=epochs, seed=a.seed,
                  max_train_scenes=cap, progress=False, **over)
        try:
            cfg = TrainConfig.from_yaml(a.config, **kw) if a.config else TrainConfig(**kw)
            cfg.validate()
        except ValueError as e:
            raise UsageError(str(e)) from None
        cfgs[name] = dataclasses.asdict(cfg)
    threads = getattr(a, "threads", None)
    rows = [evaluate(ds, None, seed=a.seed)]
    results: dict[str, dict] = {}
    try:
        if a.jobs == 1:
            for name, cd in cfgs.items():
                print(f"training {name} ({epochs} epochs) -> {cd['out']}", file=sys.stderr)
                results[name] = _table_row(name, cd, a.data, a.seed, threads)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            print(f"training {len(cfgs)} rows ({epochs} epochs), {a.jobs} at once -> {a.out}",
                  file=sys.stderr)
            with ProcessPoolExecutor(a.jobs, mp_context=mp.get_context("spawn")) as ex:
                # the language rows cost most: start them first
                futs = {name: ex.submit(_table_row, name, cfgs[name], a.data, a.seed, threads)
                        for name in sorted(cfgs, key=lambda k: -_ROW_COST[k])}
                for name, f in futs.items():
                    results[name] = f.result()
                    print(f"done {name}", file=sys.stderr)
    except ValueError as e:
        raise CommandError(f"table: {e}") from None
    rows += [results[name] for name, _ in TABLE_ROWS]
    if a.json:
        print(dumps_json({"rows": rows, "convention": "independent", "n_samples": 6},
                         indent=1))
    else:
        print(format_table(rows))
        print(f"(per-agent best of 6, independent minima; entropy: {rows[-1].get('entropy_mode')}"
              f", {rows[-1].get('entropy_units')}; test split of {a.data})")
    return 0


def cmd_sample(a: argparse.Namespace) -> int:
    import torch

    from .model import NlcapModel

    _quiet_transformers()
    ds = open_dataset(a.data)
    i = a.index if a.index is not None else ds.index_of(a.scene)
    if not 0 <= i < len(ds):
        raise UsageError(f"--index {i} outside 0..{len(ds) - 1}")
    scene = ds[i]
    p = Path(a.run)
    ck = p / "checkpoint" if (p / "checkpoint").is_dir() else p
    if not (ck / "config.json").exists():
        raise CommandError(f"{a.run}: no checkpoint here")
    model = NlcapModel.from_pretrained(ck)
    torch.manual_seed(a.seed)
    desc = None
    if a.description is not None:
        if not model.config.uses_language:
            raise UsageError(f"the {model.config.variant} model takes no description")
        desc = [{scene.track_ids[scene.focal]: a.description}]
        try:  # the words as predict reads them (a natural vocabulary's tokenizer)
            model.encode_descriptions([scene], desc)
        except ValueError as e:
            raise UsageError(f"--description: {e}") from None
    try:
        pred = model.predict([scene], a.n, descriptions=desc)[0]
    except ValueError as e:
        raise CommandError(str(e)) from None
    res = {"scenario_id": scene.scenario_id, "index": i, "model": model.config.variant,
           "samples": []}
    for n in range(a.n):
        res["samples"].append({
            "tokens": None if pred.sentences is None else list(pred.sentences[0][n]),
            "sentence": None if pred.sentences is None else " ".join(pred.sentences[0][n]),
            "trajectory": pred.trajectories[0, n].round(3).tolist(),
            "token_attention": None if pred.token_attention is None
            else pred.token_attention[0, n].round(4).tolist(),
        })
    if a.plot:
        from .viz import plot_samples

        plot_samples(scene, pred, a.plot)
        res["plot"] = a.plot
    if a.json:
        print(dumps_json(res))
    else:
        for n, s in enumerate(res["samples"]):
            print(f"sample {n}: {s['sentence']}")
        if a.plot:
            print(f"wrote {a.plot}")
    return 0


def cmd_predict(a: argparse.Namespace) -> int:
    from .export import export_predictions
    from .model import NlcapModel
    from .train import split_indices

    _quiet_transformers()
    ds = open_dataset(a.data)
    p = Path(a.run)
    ck = p / "checkpoint" if (p / "checkpoint").is_dir() else p
    if not (ck / "config.json").exists():
        raise CommandError(f"{a.run}: no checkpoint (config.json) here")
    out = Path(a.out)
    if out.exists() and not a.overwrite:
        raise UsageError(f"{out} already exists (pass --overwrite to replace it)")
    idx = split_indices(ds)[a.split] if a.split != "all" else list(range(len(ds)))
    if a.max_scenes:
        idx = idx[: a.max_scenes]
    if not idx:
        raise CommandError(f"{ds.path}: no scenes in split {a.split!r}")
    t = time.perf_counter()
    bar = None
    if not a.no_progress and sys.stderr.isatty():
        from tqdm.auto import tqdm

        bar = tqdm(total=len(idx), unit="scene", desc="predict", file=sys.stderr)
    try:
        model = NlcapModel.from_pretrained(ck)
        res = export_predictions(model, ds, out, indices=idx, n_samples=a.n_samples,
                                 seed=a.seed, fmt=a.format, batch_size=a.batch_size,
                                 overwrite=a.overwrite, progress=bar.update if bar else None)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        raise CommandError(str(e)) from None
    finally:
        if bar is not None:
            bar.close()
    res.update(split=a.split, seconds=round(time.perf_counter() - t, 2), model=model.config.variant)
    if a.json:
        print(dumps_json(res))
    else:
        print(f"{res['rows']} rows ({res['scenes']} scenes, {res['agents']} agents x "
              f"{res['n_samples']} samples) of {res['model']} in {res['out']}")
    return 0
