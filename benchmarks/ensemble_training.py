"""Should `train-wm --ensemble K` train its members as one batched module? Forward + backward
time of K separate `nn.LSTM`s (PyTorch's fused kernel, what train-wm does) against one module
that steps all K members with one batched matrix multiply (`baddbmm`) per time step.

    python benchmarks/ensemble_training.py [--members 3 --batch 16 --steps 600 --hidden 64]
"""

from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--batch", type=int, default=16, help="fillings per batch (quick: 16)")
    p.add_argument("--steps", type=int, default=600, help="model steps per filling")
    p.add_argument("--hidden", type=int, default=64, help="LSTM units (quick: 64)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--trials", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    k, b, t, h, i = args.members, args.batch, args.steps, args.hidden, 10
    x = torch.randn(b, t, i)
    lstms = [torch.nn.LSTM(i, h, batch_first=True) for _ in range(k)]
    weight = torch.randn(k, i + h, 4 * h, requires_grad=True)
    bias = torch.zeros(k, 1, 4 * h, requires_grad=True)

    def sequential() -> None:
        loss = sum(lstm(x)[0].square().mean() for lstm in lstms)
        loss.backward()

    def batched() -> None:
        hs, cs = torch.zeros(k, b, h), torch.zeros(k, b, h)
        xs, outs = x.expand(k, b, t, i), []
        for s in range(t):
            g = torch.baddbmm(bias, torch.cat([xs[:, :, s], hs], -1), weight)
            gi, gf, gg, go = g.chunk(4, -1)
            cs = gf.sigmoid() * cs + gi.sigmoid() * gg.tanh()
            hs = go.sigmoid() * cs.tanh()
            outs.append(hs)
        torch.stack(outs, 2).square().mean().backward()

    for name, fn in (("sequential nn.LSTM members", sequential), ("one batched module", batched)):
        best = float("inf")
        for _ in range(args.trials):
            start = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - start)
        print(
            f"{name}: {best * 1e3:.0f} ms per batch (K={k}, B={b}, T={t}, H={h}) -> "
            f"{k * b * t / best:,.0f} member-samples/s"
        )


if __name__ == "__main__":
    main()
