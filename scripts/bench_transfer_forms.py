"""The global term's training step in two forms: today's index buffers vs a torch.sparse tensor.

The design card holds ``T`` as a sparse tensor. This measures the training step (impulse
responses of a batch of hits, then backward into ``T``'s values) with ``T`` built as a
``torch.sparse_coo_tensor`` (both directions of every stored pair, values carrying the gradient)
and applied by ``torch.sparse.mm`` against the batch's vertex flux, beside the model's own path
(``GlobalTransfer.impulse_response``: only the edges that leave the hit's three vertices, read
by range from the source-sorted edge list, then ``scatter_add``). It checks that the two agree
(values and gradients) and prints the time per step of each, in a fresh process.

    .venv/bin/python scripts/bench_transfer_forms.py --data DIR [--batch 16] [--repeat 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="an impulse dataset (its atlas is used)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args(argv)

    import torch

    from torchsss.data.dataset import ImpulseDataset
    from torchsss.fit import build_model, load_config

    ds = ImpulseDataset(a.data)
    cfg = load_config()
    model, _ = build_model(ds.atlas, cfg, len(ds.wavelengths_nm))
    g = model.global_
    V, N, C = g.n_vertices, g.n_texels, model.channels
    gen = torch.Generator().manual_seed(0)
    texel = torch.randint(0, N, (a.batch,), generator=gen)
    channel = torch.randint(0, C, (a.batch,), generator=gen)
    print(f"vertices {V}, stored pairs {g.n_pairs}, texels {N}, batch {a.batch}")

    def ours():
        return g.impulse_response(texel, channel)

    idx = torch.stack([torch.cat([g.pair_v, g.pair_u]), torch.cat([g.pair_u, g.pair_v])])

    def sparse():
        T = g.values()  # (C, P), carries the gradient
        phi = torch.zeros(V, a.batch)
        phi.index_put_((g.texel_vertices[texel].reshape(-1),
                        torch.arange(a.batch).repeat_interleave(3)),
                       g.texel_weights[texel].reshape(-1), accumulate=True)
        out = torch.zeros(a.batch, V)
        for c in range(C):
            sel = channel == c
            if not bool(sel.any()):
                continue
            Ts = torch.sparse_coo_tensor(idx, torch.cat([T[c], T[c]]), (V, V),
                                         check_invariants=False)
            out[sel] = torch.sparse.mm(Ts, phi[:, sel]).T  # exitance at the vertices
        Mt = out.index_select(1, g.texel_vertices.reshape(-1)).reshape(a.batch, N, 3)
        return (Mt * g.texel_weights).sum(-1)

    w = torch.randn(a.batch, N, generator=gen)
    res = {}
    for name, f in (("index buffers (today)", ours), ("torch.sparse", sparse)):
        times = []
        for _ in range(a.repeat + 1):
            model.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            y = f()
            (y * w).sum().backward()
            times.append(time.perf_counter() - t0)
        grad = torch.cat([p.grad.reshape(-1) for p in model.parameters() if p.grad is not None])
        res[name] = (y.detach(), grad, min(times[1:]))
    (ya, ga, ta), (yb, gb, tb) = res.values()
    dy = float((ya - yb).abs().max() / ya.abs().max())
    dg = float((ga - gb).abs().max() / ga.abs().max())
    print(f"parity: max rel. difference, values {dy:.2e}, gradients {dg:.2e}")
    for name, (_, _, t) in res.items():
        print(f"{name:24s} {1e3 * t:9.1f} ms per step (forward + backward, best of {a.repeat})")
    print(f"torch.sparse / index buffers: {tb / ta:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
