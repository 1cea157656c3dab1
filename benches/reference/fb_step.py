#!/usr/bin/env python3
"""The FB update step of algorithms §2 in PyTorch, timed on the CPU (or a CUDA GPU): the reference for `fbm bench fb`.

Same architecture (preprocessors, two F heads, B normalised to √d, actor), same losses (measure loss with the
min of the target heads, orthonormality, DDPG actor with the straight-through clamp), element-wise gradient
clamp ±1, Adam (eps 1e-8), Polyak 0.01. Prints JSON: ms per step at the paper's size and at a small CPU size,
as the reference implementations write the step and "lean": with the two savings fbm's fused CPU step makes
(one actor forward serves the target action and the actor loss, as the actor is not updated in between; the
actor loss back-propagates through F without F's weight gradients), so that the comparison is like for like.

Usage: benches/reference/fb_step.py [--steps 10] [--threads 2] [--device cpu|cuda] [--serve paper|small [--lean]]   (needs `pip install torch`;
--serve: one size's steps timed one at a time for benches/paired.py)
"""
import argparse
import copy
import json
import math
import sys
import time

import torch
from torch import nn
import torch.nn.functional as F


def preprocessor(i, p):
    return nn.Sequential(nn.Linear(i, p), nn.LayerNorm(p), nn.Tanh(), nn.Linear(p, p), nn.ReLU())


class Forward(nn.Module):
    def __init__(self, od, ad, d, p, h):
        super().__init__()
        self.sa, self.sz = preprocessor(od + ad, p), preprocessor(od + d, p)
        self.h1 = nn.Sequential(nn.Linear(2 * p, h), nn.ReLU(), nn.Linear(h, d))
        self.h2 = nn.Sequential(nn.Linear(2 * p, h), nn.ReLU(), nn.Linear(h, d))

    def forward(self, o, a, z):
        h = torch.cat([self.sa(torch.cat([o, a], 1)), self.sz(torch.cat([o, z], 1))], 1)
        return self.h1(h), self.h2(h)


class Backward(nn.Module):
    def __init__(self, gd, d, h):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(gd, h), nn.LayerNorm(h), nn.Tanh(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, d))
        self.d = d

    def forward(self, g):
        return math.sqrt(self.d) * F.normalize(self.net(g), dim=1)


class Actor(nn.Module):
    def __init__(self, od, ad, d, p, h):
        super().__init__()
        self.s, self.sz = preprocessor(od, p), preprocessor(od + d, p)
        self.head = nn.Sequential(nn.Linear(2 * p, h), nn.ReLU(), nn.Linear(h, ad))

    def mu(self, o, z):
        return torch.tanh(self.head(torch.cat([self.s(o), self.sz(torch.cat([o, z], 1))], 1)))

    def forward(self, o, z, noise):
        return smooth(self.mu(o, z), noise)


def smooth(mu, noise):
    x = mu + noise.clamp(-0.3, 0.3)
    return x + (x.clamp(-1 + 1e-6, 1 - 1e-6) - x).detach()


def fb_loss(f1, f2, bn, target, off):
    """The measure loss of both heads and the orthonormality loss (algorithms §2.3, §2.4)."""
    n = bn.shape[0]
    loss = 0
    for fk in (f1, f2):
        m = fk @ bn.T
        loss = loss + 0.5 * ((m - target).pow(2) * off).sum() / (n * (n - 1)) - m.diag().mean()
    c = bn @ bn.T
    return loss + (c.pow(2) * off).sum() / (n * (n - 1)) - 2 * c.diag().mean()


def clamped_step(opt, params):
    """Element-wise gradient clamp ±1, then the optimiser step."""
    for prm in params:
        prm.grad.clamp_(-1, 1)
    opt.step()


def polyak(pairs, tau=0.01):
    with torch.no_grad():
        for tgt, src in pairs:
            for pt, ps in zip(tgt.parameters(), src.parameters()):
                pt.mul_(1 - tau).add_(tau * ps)


def bench(od, ad, d, p, fh, bh, ah, n, steps, lean=False, timer=None):
    f, b, actor = Forward(od, ad, d, p, fh), Backward(od, d, bh), Actor(od, ad, d, p, ah)
    f_t, b_t = copy.deepcopy(f), copy.deepcopy(b)
    opt_fb = torch.optim.Adam(list(f.parameters()) + list(b.parameters()), lr=1e-4, eps=1e-8)
    opt_a = torch.optim.Adam(actor.parameters(), lr=1e-4, eps=1e-8)
    off = 1 - torch.eye(n)
    obs, act, nobs, goal, ngoal = torch.randn(n, od), torch.rand(n, ad) * 2 - 1, torch.randn(n, od), torch.randn(n, od), torch.randn(n, od)

    def step():
        z = math.sqrt(d) * F.normalize(torch.randn(n, d), dim=1)
        with torch.no_grad():
            mix = torch.rand(n) < 0.5
            z[mix] = b(goal[torch.randperm(n)])[mix]
        if lean:
            mu = actor.mu(nobs, z)
        with torch.no_grad():
            a_next = smooth(mu.detach(), 0.2 * torch.randn(n, ad)) if lean else actor(nobs, z, 0.2 * torch.randn(n, ad))
            tf1, tf2 = f_t(nobs, a_next, z)
            tb = b_t(ngoal)
            target = 0.98 * torch.min(tf1 @ tb.T, tf2 @ tb.T)
        f1, f2 = f(obs, act, z)
        bn = b(ngoal)
        loss = fb_loss(f1, f2, bn, target, off)
        opt_fb.zero_grad(set_to_none=True)
        loss.backward()
        clamped_step(opt_fb, list(f.parameters()) + list(b.parameters()))
        a = smooth(mu, 0.2 * torch.randn(n, ad)) if lean else actor(nobs, z, 0.2 * torch.randn(n, ad))
        if lean:
            f.requires_grad_(False)
        q1, q2 = f(nobs, a, z)
        actor_loss = -torch.min((q1 * z).sum(1), (q2 * z).sum(1)).mean()
        opt_a.zero_grad(set_to_none=True)
        actor_loss.backward()
        f.requires_grad_(True)
        clamped_step(opt_a, actor.parameters())
        polyak(((f_t, f), (b_t, b)))

    return (timer or timed)(step, steps)


_sync = lambda: None  # waits for the device's queue (CUDA); nothing on the CPU


def use_device(device):
    """Builds every tensor and module on `device` (cpu or cuda) from here on; the timers wait for its queue."""
    global _sync
    torch.set_default_device(device)
    if device.startswith("cuda"):
        _sync = torch.cuda.synchronize
    return device


def timed(step, steps):
    """Milliseconds per call of `step` over `steps` calls, after two warm-up calls."""
    for _ in range(2):
        step()
    _sync()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    _sync()
    return 1e3 * (time.perf_counter() - t) / steps


def serve(step, _steps=None):
    """The `--serve` protocol of benches/paired.py: two warm-up steps, `ready`, then one timed step per
    `step` line read, its milliseconds written back; ends at end of input."""
    for _ in range(2):
        step()
    _sync()
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() != "step":
            break
        t = time.perf_counter()
        step()
        _sync()
        print(f"{1e3 * (time.perf_counter() - t):.4f}", flush=True)
    return None


def main(bench=bench, doc=__doc__):
    """Times `bench` at the paper's size and the small size, as written and lean; prints JSON (or, with
    `--serve SIZE`, serves one size's steps to benches/paired.py)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--serve", choices=["paper", "small"], help="serve this size's steps on stdin/stdout")
    ap.add_argument("--lean", action="store_true", help="with --serve: the lean step")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    args = ap.parse_args()
    use_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    paper_size = (24, 6, 50, 512, 1024, 512, 1024, 512)
    small_size = (24, 6, 50, 256, 256, 256, 256, 256)
    if args.serve:
        size = paper_size if args.serve == "paper" else small_size
        bench(*size, 0, lean=args.lean, timer=serve)
        return
    out = {"torch": torch.__version__, "threads": args.threads, "device": args.device}
    out["paper_ms"] = bench(*paper_size, args.steps)
    out["small_ms"] = bench(*small_size, args.steps)
    out["paper_lean_ms"] = bench(*paper_size, args.steps, lean=True)
    out["small_lean_ms"] = bench(*small_size, args.steps, lean=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
