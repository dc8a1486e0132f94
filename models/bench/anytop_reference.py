#!/usr/bin/env python3
"""PyTorch eager reference for the issue's AnyTop-size speed anchor, measured on *this* machine.

The issue quotes PyTorch eager timings of an AnyTop-sized denoiser (d 128, 4 layers, 4 heads,
FFN 1024; 1.4 M parameters) on the machine it was written on: 1.29 s for 10 poses with
DDPM-100, 0.32 s with DDIM-25, about 34 poses/s at batch 128. Our machines differ from run to
run (the 2048^3 f32 GEMM has ranged from 97 to 484 GFLOP/s between sessions), so a ratio
against those numbers compares two machines. This script runs the same-size network, built
the way `models/src/net` builds ours, in PyTorch eager with 2 threads, so that
`vips-bench --repeats 5` run beside it gives a same-machine ratio.

The network: one token per joint, `(e_x(c_in x_t) | e_P(P)) + e_F(F) + e_t(t)`; 4 pre-norm
layers with skeletal attention (per head, `logit_ij = (q_i.k_j + q_i.Eq[r_ij] + k_j.Ek[r_ij]) /
sqrt(d_head)` summed over the pair's hop-distance class and edge-type class, as in
`models/src/net/attention.rs`); a final LayerNorm and a 2-layer GELU head to 3 values; EDM
preconditioning. Random weights. The per-rig terms (e_P, e_F, the relation indices) are
computed once, as our `PreparedRig` does. The rig is a 50-joint chain-and-branch tree.

Usage (torch is not a project dependency; install it into a throwaway venv):

    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch numpy
    /tmp/tv/bin/python models/bench/anytop_reference.py --repeats 5

It prints a Markdown table of medians (and min-max) in the layout of `vips-bench`.
"""

import argparse
import math
import statistics
import time

import torch
from torch import nn
import torch.nn.functional as F

MAX_HOPS = 5
EDGE_TYPES = 6  # self, parent, child, sibling, none, end effector (our EdgeType::COUNT)
T = 100


class Block(nn.Module):
    def __init__(self, d, heads, ffn, relations):
        super().__init__()
        self.h, self.dh = heads, d // heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.rel_q = nn.Parameter(torch.randn(relations, d) * 0.1)
        self.rel_k = nn.Parameter(torch.randn(relations, d) * 0.1)
        self.out = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.ff1 = nn.Linear(d, ffn)
        self.ff2 = nn.Linear(ffn, d)

    def forward(self, x, hop, edge):
        b, j, d = x.shape
        h, dh, r = self.h, self.dh, self.rel_q.shape[0]
        q, k, v = self.qkv(self.ln1(x)).view(b, j, 3, h, dh).permute(2, 0, 3, 1, 4)
        # Every node's projection onto every relation class: [B, H, J, R].
        qe = q @ self.rel_q.view(r, h, dh).permute(1, 2, 0)
        ke = k @ self.rel_k.view(r, h, dh).permute(1, 2, 0)
        hop_i = hop.expand(b, h, j, j)
        edge_i = edge.expand(b, h, j, j)
        bias_q = qe.gather(3, hop_i) + qe.gather(3, edge_i)
        # The key term indexes by the key node j: gather along the transposed table.
        bias_k = (ke.gather(3, hop_i.transpose(2, 3)) + ke.gather(3, edge_i.transpose(2, 3))).transpose(2, 3)
        logits = (q @ k.transpose(2, 3) + bias_q + bias_k) / math.sqrt(dh)
        o = torch.softmax(logits, dim=-1) @ v
        x = x + self.out(o.transpose(1, 2).reshape(b, j, d))
        return x + self.ff2(F.gelu(self.ff1(self.ln2(x))))


class Denoiser(nn.Module):
    def __init__(self, d=128, layers=4, heads=4, ffn=1024, features=32, freqs=64, sigma=0.7):
        super().__init__()
        self.sigma, self.freqs = sigma, freqs
        self.in_x = nn.Linear(3, d // 2)
        self.in_p = nn.Linear(3, d - d // 2)
        self.in_f = nn.Linear(features, d)
        self.time1 = nn.Linear(2 * freqs, d)
        self.time2 = nn.Linear(d, d)
        relations = MAX_HOPS + 1 + EDGE_TYPES
        self.blocks = nn.ModuleList(Block(d, heads, ffn, relations) for _ in range(layers))
        self.final_ln = nn.LayerNorm(d)
        self.head1 = nn.Linear(d, d)
        self.head2 = nn.Linear(d, 3)
        k = torch.arange(freqs, dtype=torch.float32)
        self.register_buffer("freq", torch.exp(-math.log(10_000.0) * k / freqs))

    def prepare(self, rest, feats):
        """The per-rig token part `(0 | e_P(P)) + e_F(F)`, computed once per rig."""
        p = self.in_p(rest)
        zeros = torch.zeros(rest.shape[0], self.in_x.out_features)
        return torch.cat([zeros, p], 1) + self.in_f(feats)

    def forward(self, x_t, t, alpha_bar, rig_token, hop, edge):
        # EDM preconditioning of the x0 prediction (per row).
        a = alpha_bar[t].view(-1, 1, 1)
        s2 = self.sigma**2
        den = a * s2 + (1 - a)
        c_in, c_skip, c_out = den.rsqrt(), a.sqrt() * s2 / den, (s2 * (1 - a)).sqrt() / den.sqrt()
        args = t.float().view(-1, 1) * self.freq.view(1, -1)
        temb = self.time2(F.silu(self.time1(torch.cat([args.sin(), args.cos()], 1))))
        xe = self.in_x(c_in * x_t)
        pad = torch.zeros(*xe.shape[:2], rig_token.shape[1] - xe.shape[2])
        h = torch.cat([xe, pad], 2) + rig_token.unsqueeze(0) + temb.unsqueeze(1)
        for blk in self.blocks:
            h = blk(h, hop, edge)
        out = self.head2(F.gelu(self.head1(self.final_ln(h))))
        return c_skip * x_t + c_out * out


def cosine_alpha_bar(steps=T, s=0.008):
    t = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    ab = (f[1:] / f[0]).clamp(min=1e-5)
    return ab.float()


def tree(n=50):
    """A 50-joint tree: a spine of 10 with 8 limbs of 5 (parents before children)."""
    parents = [None] + list(range(9))
    for limb in range(8):
        start = (limb * 9) // 8
        prev = start
        for _ in range(5):
            parents.append(prev)
            prev = len(parents) - 1
    parents = parents[:n]
    adj = [[] for _ in parents]
    for c, p in enumerate(parents):
        if p is not None:
            adj[c].append(p)
            adj[p].append(c)
    hop = torch.full((n, n), MAX_HOPS, dtype=torch.long)
    for s in range(n):
        dist, frontier = {s: 0}, [s]
        while frontier:
            nxt = []
            for u in frontier:
                for w in adj[u]:
                    if w not in dist:
                        dist[w] = dist[u] + 1
                        nxt.append(w)
            frontier = nxt
        for w, dd in dist.items():
            hop[s, w] = min(dd, MAX_HOPS)
    base = MAX_HOPS + 1
    edge = torch.full((n, n), base + 4, dtype=torch.long)
    for c, p in enumerate(parents):
        for s, q in enumerate(parents):
            if p is not None and p == q:
                edge[c, s] = base + 3
    leaves = [i for i in range(n) if i not in parents]
    for i in range(n):
        for j in leaves:
            edge[i, j] = base + 5
    for c, p in enumerate(parents):
        if p is not None:
            edge[c, p] = base + 1
            edge[p, c] = base + 2
    for i in range(n):
        edge[i, i] = base
    return hop, edge


@torch.inference_mode()
def sample(model, ab, rig, hop, edge, count, plan, eta, gen):
    """DDPM (plan = every step, eta 1) or DDIM over `plan` (descending timesteps)."""
    n = rig.shape[0]
    x = torch.randn(count, n, 3, generator=gen)
    for i, t in enumerate(plan):
        tt = torch.full((count,), t, dtype=torch.long)
        x0 = model(x, tt, ab, rig, hop, edge)
        a_t = ab[t]
        a_prev = ab[plan[i + 1]] if i + 1 < len(plan) else torch.tensor(1.0)
        eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
        sig = eta * ((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)).clamp(min=0).sqrt()
        x = a_prev.sqrt() * x0 + (1 - a_prev - sig**2).clamp(min=0).sqrt() * eps
        if i + 1 < len(plan):
            x = x + sig * torch.randn(x.shape, generator=gen)
    return x


def timed(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times), max(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--joints", type=int, default=50)
    ap.add_argument("--batches", default="1,8,32,128")
    ap.add_argument("--gemm", type=int, default=2048)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    model = Denoiser().eval()
    params = sum(p.numel() for p in model.parameters())
    ab = cosine_alpha_bar()
    hop, edge = tree(args.joints)
    n = hop.shape[0]
    with torch.inference_mode():
        rig = model.prepare(torch.randn(n, 3) * 0.3, torch.randn(n, 32))
    gen = torch.Generator().manual_seed(1)
    ddpm = list(range(T - 1, -1, -1))
    ddim = [round(T - 1 - k * (T - 1) / 24) for k in range(25)]
    print("# anytop_reference.py (PyTorch eager)")
    print(f"torch {torch.__version__}; threads {torch.get_num_threads()}; {params} parameters; {n} joints")
    if args.gemm:
        a = torch.randn(args.gemm, args.gemm)
        b = torch.randn(args.gemm, args.gemm)
        best = min(timed(lambda: a @ b, 1)[1] for _ in range(5))
        print(f"torch f32 GEMM {args.gemm}^3: {2 * args.gemm**3 / best / 1e9:.1f} GFLOP/s (best of 5)")
    print()
    print("| measurement | median s | min-max s | poses/s |")
    print("|---|---|---|---|")
    rows = [
        ("10 poses DDPM-100", 10, ddpm, 1.0),
        ("10 poses DDIM-25", 10, ddim, 0.0),
    ] + [(f"batch {bs} DDIM-25", bs, ddim, 0.0) for bs in map(int, args.batches.split(","))]
    for label, count, plan, eta in rows:
        med, lo, hi = timed(lambda: sample(model, ab, rig, hop, edge, count, plan, eta, gen), args.repeats)
        print(f"| {label} | {med:.4f} | {lo:.4f}-{hi:.4f} | {count / med:.1f} |", flush=True)


if __name__ == "__main__":
    main()
