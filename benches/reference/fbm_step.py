#!/usr/bin/env python3
"""The FB-M update step of algorithms §5.4 in PyTorch (torch.nn.GRU), timed on the CPU (or a CUDA GPU): the reference for
`fbm bench fb --methods fbm`.

Enc_GRU as algorithms §5.3 (per-step preprocessor Linear → LayerNorm → Tanh → Linear → ReLU, a 1-layer GRU from h0 = 0,
the final hidden state, Linear → ReLU; B to d without the ReLU, normalised to √d) for F, B and π, with target
copies of F and B; the algorithms §5.4 losses (F at the s windows, the target from the s' windows with a' in the last
action slot, the actor at the s' windows), element-wise gradient clamp ±1, Adam (eps 1e-8), Polyak 0.01.
Random windows of walker's widths (obs 24, act 6). Prints JSON: ms per step at the paper's size (widths as
algorithms §5.3, batch 512, L = L_B = 32) and at the small size (widths 256, batch 256, L = L_B = 8).

Usage: benches/reference/fbm_step.py [--steps 5] [--threads 2] [--device cpu|cuda] [--serve paper|small]   (needs `pip install torch`;
--serve: one size's steps timed one at a time for benches/paired.py)
"""
import argparse
import copy
import json
import math
import time

import torch
from torch import nn
import torch.nn.functional as F

from fb_step import clamped_step, fb_loss, polyak, preprocessor, serve, smooth, timed, use_device


class EncGru(nn.Module):
    def __init__(self, i, p, h, out, relu):
        super().__init__()
        self.pre, self.gru, self.post = preprocessor(i, p), nn.GRU(p, h, batch_first=True), nn.Linear(h, out)
        self.relu = relu

    def forward(self, x):  # [N, L, in]
        _, h = self.gru(self.pre(x))
        y = self.post(h[0])
        return F.relu(y) if self.relu else y


class Forward(nn.Module):
    def __init__(self, od, ad, d, p, fh, hd):
        super().__init__()
        self.enc, self.sz = EncGru(od + ad, p, hd, p, True), preprocessor(od + d, p)
        self.h1 = nn.Sequential(nn.Linear(2 * p, fh), nn.ReLU(), nn.Linear(fh, d))
        self.h2 = nn.Sequential(nn.Linear(2 * p, fh), nn.ReLU(), nn.Linear(fh, d))

    def forward(self, ow, aw, z):
        h = torch.cat([self.enc(torch.cat([ow, aw], 2)), self.sz(torch.cat([ow[:, -1], z], 1))], 1)
        return self.h1(h), self.h2(h)


class Backward(nn.Module):
    def __init__(self, gd, ad, d, p, hd):
        super().__init__()
        self.enc, self.d = EncGru(gd + ad, p, hd, d, False), d

    def forward(self, gw, aw):
        return math.sqrt(self.d) * F.normalize(self.enc(torch.cat([gw, aw], 2)), dim=1)


class Actor(nn.Module):
    def __init__(self, od, ad, d, p, ah, hd):
        super().__init__()
        self.enc, self.sz = EncGru(od + ad, p, hd, p, True), preprocessor(od + d, p)
        self.head = nn.Sequential(nn.Linear(2 * p, ah), nn.ReLU(), nn.Linear(ah, ad))

    def forward(self, ow, aw, z, noise):  # staggered (o_{k+1}, a_k)
        mu = torch.tanh(self.head(torch.cat([self.enc(torch.cat([ow, aw], 2)), self.sz(torch.cat([ow[:, -1], z], 1))], 1)))
        return smooth(mu, noise)


def bench(od, ad, d, p, fh, ah, hd, n, l, steps, timer=None):
    f, b, actor = Forward(od, ad, d, p, fh, hd), Backward(od, ad, d, p, hd), Actor(od, ad, d, p, ah, hd)
    f_t, b_t = copy.deepcopy(f), copy.deepcopy(b)
    opt_fb = torch.optim.Adam(list(f.parameters()) + list(b.parameters()), lr=1e-4, eps=1e-8)
    opt_a = torch.optim.Adam(actor.parameters(), lr=1e-4, eps=1e-8)
    off = 1 - torch.eye(n)
    obs_w, nobs_w = torch.randn(n, l, od), torch.randn(n, l, od)
    act_w = torch.rand(n, l, ad) * 2 - 1
    goal_w, goal_a, ngoal_w, ngoal_a = torch.randn(n, l, od), torch.rand(n, l, ad), torch.randn(n, l, od), torch.rand(n, l, ad)

    def step():
        z = math.sqrt(d) * F.normalize(torch.randn(n, d), dim=1)
        with torch.no_grad():
            mix = torch.rand(n) < 0.5
            perm = torch.randperm(n)
            z[mix] = b(goal_w[perm], goal_a[perm])[mix]
            a_next = actor(nobs_w, act_w, z, 0.2 * torch.randn(n, ad))
            next_acts = torch.cat([act_w[:, 1:], a_next[:, None]], 1)
            tf1, tf2 = f_t(nobs_w, next_acts, z)
            tb = b_t(ngoal_w, ngoal_a)
            target = 0.98 * torch.min(tf1 @ tb.T, tf2 @ tb.T)
        f1, f2 = f(obs_w, act_w, z)
        bn = b(ngoal_w, ngoal_a)
        loss = fb_loss(f1, f2, bn, target, off)
        opt_fb.zero_grad(set_to_none=True)
        loss.backward()
        clamped_step(opt_fb, list(f.parameters()) + list(b.parameters()))
        a = actor(nobs_w, act_w, z, 0.2 * torch.randn(n, ad))
        acts = torch.cat([act_w[:, 1:], a[:, None]], 1)
        f.requires_grad_(False)  # the actor loss steps the actor only
        q1, q2 = f(nobs_w, acts, z)
        actor_loss = -torch.min((q1 * z).sum(1), (q2 * z).sum(1)).mean()
        opt_a.zero_grad(set_to_none=True)
        actor_loss.backward()
        f.requires_grad_(True)
        clamped_step(opt_a, actor.parameters())
        polyak(((f_t, f), (b_t, b)))

    return (timer or timed)(step, steps)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", default="paper,small")
    ap.add_argument("--serve", choices=["paper", "small"], help="serve this size's steps on stdin/stdout (benches/paired.py)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    args = ap.parse_args()
    use_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    sizes = {"paper": (24, 6, 50, 512, 1024, 1024, 512, 512, 32), "small": (24, 6, 50, 256, 256, 256, 256, 256, 8)}
    if args.serve:
        bench(*sizes[args.serve], 0, timer=serve)
        return
    out = {"torch": torch.__version__, "threads": args.threads, "device": args.device}
    for name in args.sizes.split(","):
        out[f"{name}_ms"] = bench(*sizes[name], args.steps)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
