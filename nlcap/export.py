"""World-frame predictions of a dataset split, written as a parquet file.

One row per (scene, agent, sample), the columns of the Argoverse 2 motion-forecasting
challenge's submission first (``av2.datasets.motion_forecasting.eval.submission``):

``scenario_id`` (str), ``track_id`` (str), ``probability`` (float: the model's N samples are
equally likely draws of the joint future, so 1 / N each; per scene and track they sum to 1),
``predicted_trajectory_x`` / ``predicted_trajectory_y`` (the future steps in world metres,
the dataset's own frame).

``fmt="nlcap"`` (the default) adds ``sample`` (the draw's index: the same index across a
scene's agents is one joint future), ``focal`` (the scene's focal agent) and ``sentence``
(the description the draw decoded from, words joined by spaces; null for plain
decoders). ``fmt="av2"`` keeps the
five challenge columns only and refuses a model that does not predict the challenge's 60
steps at 0.1 s.

Samples are seeded: one random stream serves the whole export, so the same call (model,
data, split, N, seed, batch size) writes the same file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

AV2_COLUMNS = ("scenario_id", "track_id", "probability", "predicted_trajectory_x",
               "predicted_trajectory_y")
FORMATS = ("nlcap", "av2")
AV2_FUTURE_STEPS, AV2_DT = 60, 0.1


def _schema(fmt: str):
    import pyarrow as pa

    fields = [pa.field("scenario_id", pa.string()), pa.field("track_id", pa.string()),
              pa.field("probability", pa.float64()),
              pa.field("predicted_trajectory_x", pa.list_(pa.float64())),
              pa.field("predicted_trajectory_y", pa.list_(pa.float64()))]
    if fmt == "nlcap":
        fields += [pa.field("sample", pa.int32()), pa.field("focal", pa.bool_()),
                   pa.field("sentence", pa.string())]
    return pa.schema(fields)


def _table(preds, scenes, fmt: str):
    """The rows of one chunk as an Arrow table (columns built whole, not row by row)."""
    import pyarrow as pa

    schema = _schema(fmt)
    sid, tid, traj, prob, sample, focal, sent = [], [], [], [], [], [], []
    for p, s in zip(preds, scenes):
        na, n = p.trajectories.shape[:2]
        if na == 0:
            continue
        sid += [s.scenario_id] * (na * n)
        tid += [str(t) for t in p.track_ids for _ in range(n)]
        traj.append(p.trajectories.reshape(na * n, -1, 2))
        prob.append(np.full(na * n, 1.0 / n))
        sample.append(np.tile(np.arange(n, dtype=np.int32), na))
        focal.append(np.repeat(np.asarray(p.agent_index) == int(s.focal), n))
        sent += ([None] * (na * n) if p.sentences is None else
                 [" ".join(w) for words in p.sentences for w in words])
    if not traj:
        return schema.empty_table()
    xy = np.concatenate(traj).astype(np.float64)  # [R, T, 2]
    r, t = xy.shape[:2]
    off = pa.array(np.arange(0, (r + 1) * t, t, dtype=np.int32))
    cols = {"scenario_id": pa.array(sid, pa.string()), "track_id": pa.array(tid, pa.string()),
            "probability": pa.array(np.concatenate(prob)),
            "predicted_trajectory_x": pa.ListArray.from_arrays(off, pa.array(xy[..., 0].ravel())),
            "predicted_trajectory_y": pa.ListArray.from_arrays(off, pa.array(xy[..., 1].ravel()))}
    if fmt == "nlcap":
        cols.update(sample=pa.array(np.concatenate(sample)), focal=pa.array(np.concatenate(focal)),
                    sentence=pa.array(sent, pa.string()))
    return pa.table(cols, schema=schema)


def export_predictions(model, ds, out: str | os.PathLike, *, indices: Sequence[int] | None = None,
                       n_samples: int = 6, seed: int = 0, fmt: str = "nlcap",
                       batch_size: int = 64, overwrite: bool = False,
                       progress=None) -> dict[str, Any]:
    """Predict the scenes ``ds[indices]`` (default: all) with ``model`` and write the world-
    frame samples to ``out`` (parquet; see the module docstring), atomically. Returns a
    summary: ``scenes``, ``agents``, ``rows``, ``n_samples``, ``format``, ``out``."""
    import pyarrow.parquet as pq
    import torch

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be positive, got {n_samples}")
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (pass --overwrite to replace it)")
    c = model.config
    if fmt == "av2" and (c.future_steps != AV2_FUTURE_STEPS
                         or (c.dt is not None and abs(c.dt - AV2_DT) > 1e-9)):
        raise ValueError(f"the Argoverse 2 challenge scores {AV2_FUTURE_STEPS} future steps at "
                         f"{AV2_DT} s; this model predicts {c.future_steps} steps"
                         + (f" at {c.dt:g} s" if c.dt is not None else ""))
    idx = list(range(len(ds))) if indices is None else [int(i) for i in indices]
    if not idx:
        raise ValueError(f"{ds.path}: no scenes to predict")
    schema = _schema(fmt)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    gen = torch.Generator(device=model.device)
    gen.manual_seed(int(seed))
    scenes_done = agents = rows = 0
    try:
        with pq.ParquetWriter(tmp, schema) as w:
            for k in range(0, len(idx), batch_size):
                chunk = ds.scenes(idx[k: k + batch_size])
                preds = model.predict(chunk, n_samples, generator=gen, batch_size=batch_size)
                tb = _table(preds, chunk, fmt)
                w.write_table(tb)
                scenes_done += len(chunk)
                agents += sum(len(p.track_ids) for p in preds)
                rows += tb.num_rows
                if progress is not None:
                    progress(len(chunk))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"out": str(out), "format": fmt, "scenes": scenes_done, "agents": agents,
            "rows": rows, "n_samples": n_samples, "seed": seed,
            "columns": list(schema.names)}
