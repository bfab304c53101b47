"""What one call of the token encoder's LSTM costs under autograd (CPU, one thread).

    python bench/lstm_calls.py [--steps 1 2 3 5 9] [--rows 16 52 192] [--reps 40] [--json]

The decoder re-runs the token LSTM once per future step over the suffixes that name an
agent (``LanguageContext.step``), with the block-diagonally packed weights of
``LanguageContext.pack_weights`` (the paper's sizes: 4-wide embeddings and hidden state,
4 sequences per LSTM row). For ``steps`` x ``rows`` (packed LSTM rows) it times the forward
and backward of the fused sequence kernel (``torch.lstm``, as ``run`` calls it) against
stepping ``torch.lstm_cell`` once per token: best of ``--reps``, microseconds. It says
whether a batch's suffixes are worth splitting by length (one call more against the padded
steps it saves) and when stepping the cell is cheaper.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2, 3, 5, 9])
    p.add_argument("--rows", type=int, nargs="+", default=[16, 52, 192])
    p.add_argument("--reps", type=int, default=40)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if min(a.steps + a.rows) < 1 or a.reps < 1:
        p.error("--steps, --rows and --reps must be at least 1")

    import torch

    torch.set_num_threads(1)
    from nlcap.model.decoder import LanguageContext
    from nlcap.model.encoder import lstm_seq

    torch.manual_seed(0)
    ctx = LanguageContext(embed_dim=4, token_hidden=4, decoder_hidden=32, max_agents=4)
    packed = ctx.pack_weights(torch.device("cpu"))
    weights = [w.detach().clone().requires_grad_(True) for w in packed["weights"]]
    width = packed["k"] * ctx.token_encoder.hidden_size  # one packed row's state
    inp = packed["k"] * ctx.token_encoder.input_size

    def fused(x, h, c):
        return lstm_seq(x, (h.unsqueeze(0), c.unsqueeze(0)), weights)[0]

    def cell(x, h, c):
        outs = []
        for t in range(x.shape[0]):
            h, c = torch.lstm_cell(x[t], (h, c), *weights)
            outs.append(h)
        return torch.stack(outs)

    def best(fn, n, r):
        x = torch.randn(n, r, inp, requires_grad=True)
        h = torch.zeros(r, width, requires_grad=True)
        c = torch.zeros(r, width)
        b = float("inf")
        for _ in range(a.reps + 1):
            t = time.perf_counter()
            fn(x, h, c).sum().backward()
            b = min(b, time.perf_counter() - t)
        return round(b * 1e6, 1)

    out = {f"{kind}_{n}x{r}": best(fn, n, r) for r in a.rows for n in a.steps
           for kind, fn in (("fused", fused), ("cell", cell))}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"packed LSTM rows of {packed['k']} sequences; forward + backward, microseconds")
    print(f"{'rows':>5s} {'kernel':>6s} " + " ".join(f"{f'{n} steps':>9s}" for n in a.steps))
    for r in a.rows:
        for kind in ("fused", "cell"):
            print(f"{r:5d} {kind:>6s} " + " ".join(f"{out[f'{kind}_{n}x{r}']:9.1f}"
                                                  for n in a.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
