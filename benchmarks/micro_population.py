"""Why a population does not batch the arithmetic on a CPU: a 5-step GRU forward and backward of
N seeds' 32 rows, with each seed's own weights as batched products (torch.baddbmm), one seed
after another (nn.GRUCell), and all N * 32 rows through one set of weights (the arithmetic rate
a population would need to gain from).

    python benchmarks/micro_population.py [--seeds 5] [--repeats 30]
"""

from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--rows", type=int, default=32)
    p.add_argument("--repeats", type=int, default=30)
    a = p.parse_args()
    torch.set_num_threads(1)
    N, B, I, H = a.seeds, a.rows, 128, 256
    Wi = torch.randn(N, I, 3 * H, requires_grad=True)
    Wh = torch.randn(N, H, 3 * H, requires_grad=True)
    bi = torch.zeros(N, 1, 3 * H, requires_grad=True)
    bh = torch.zeros(N, 1, 3 * H, requires_grad=True)
    x, h = torch.randn(N, B, I), torch.randn(N, B, H)
    cells = [torch.nn.GRUCell(I, H) for _ in range(N)]

    def batched():
        hh = h
        for _ in range(5):
            gi, gh = torch.baddbmm(bi, x, Wi), torch.baddbmm(bh, hh, Wh)
            ir, iz, i_n = gi.chunk(3, -1)
            hr, hz, h_n = gh.chunk(3, -1)
            r, z = torch.sigmoid(ir + hr), torch.sigmoid(iz + hz)
            n = torch.tanh(i_n + r * h_n)
            hh = n + z * (hh - n)
        hh.sum().backward()

    def one_after_another():
        for i in range(N):
            hh = h[i]
            for _ in range(5):
                hh = cells[i](x[i], hh)
            hh.sum().backward()

    def shared_weights():
        hh, xx = h.reshape(N * B, H), x.reshape(N * B, I)
        for _ in range(5):
            hh = cells[0](xx, hh)
        hh.sum().backward()

    for fn in (batched, one_after_another, shared_weights):
        fn()
        t = time.perf_counter()
        for _ in range(a.repeats):
            fn()
        print(f"{fn.__name__:18s} {(time.perf_counter() - t) / a.repeats * 1000:6.1f} ms")


if __name__ == "__main__":
    main()
