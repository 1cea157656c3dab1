#!/usr/bin/env python3
"""The HILP update step of algorithms §4 in PyTorch, timed on the CPU (or a CUDA GPU): the reference for `fbm bench fb
--methods hilp`.

Same networks as fbm's HILP (two φ MLPs `Linear → LN → Tanh → Linear → ReLU → Linear` to d, unnormalised, with
Polyak targets; ψ with FB's F architecture and its target; FB's actor), same losses (the expectile value loss
on temporal distance with the min of the target values, the successor-feature TD loss of the centred cumulant
with the min-Q target head, the DDPG actor), z mixing with `torch.linalg.pinv` of the features' covariance,
element-wise gradient clamp ±1, Adam (eps 1e-8; φ lr 5e-4, ψ and actor 1e-4), Polyak 0.005 (φ) and 0.01 (ψ).
Prints JSON: ms per step at the paper's size and at a small CPU size, as the reference writes the step and
"lean" (one actor forward for the target action and the actor loss; the actor loss without ψ's weight
gradients), the two savings fbm's fused step makes.

Usage: benches/reference/hilp_step.py [--steps 10] [--threads 2] [--device cpu|cuda] [--serve paper|small [--lean]]   (needs `pip install torch`;
--serve: one size's steps timed one at a time for benches/paired.py)
"""
import copy
import math

import torch
from torch import nn
import torch.nn.functional as F

from fb_step import Actor, Forward, clamped_step, main, polyak, smooth, timed


def phi_net(gd, d, h):
    return nn.Sequential(nn.Linear(gd, h), nn.LayerNorm(h), nn.Tanh(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, d))


def value(phi, s, g):
    return -((phi(s) - phi(g)).pow(2).sum(1).clamp_min(1e-6).sqrt())


def bench(od, ad, d, p, fh, bh, ah, n, steps, lean=False, timer=None):
    phi1, phi2 = phi_net(od, d, bh), phi_net(od, d, bh)
    phi1_t, phi2_t = copy.deepcopy(phi1), copy.deepcopy(phi2)
    sf, actor = Forward(od, ad, d, p, fh), Actor(od, ad, d, p, ah)
    sf_t = copy.deepcopy(sf)
    phi_params = list(phi1.parameters()) + list(phi2.parameters())
    opt_phi = torch.optim.Adam(phi_params, lr=5e-4, eps=1e-8)
    opt_sf = torch.optim.Adam(sf.parameters(), lr=1e-4, eps=1e-8)
    opt_a = torch.optim.Adam(actor.parameters(), lr=1e-4, eps=1e-8)
    obs, act, nobs = torch.randn(n, od), torch.rand(n, ad) * 2 - 1, torch.randn(n, od)
    goal, ngoal, fgoal = torch.randn(n, od), torch.randn(n, od), torch.randn(n, od)
    fgoal[::4] = goal[::4]
    mean = torch.zeros(d)

    def step():
        nonlocal mean
        # φ: expectile value loss on temporal distance (algorithms §4.3)
        with torch.no_grad():
            reached = ((goal - fgoal).norm(dim=1) < 1e-6).float()
            r, m = reached - 1, 1 - reached
            v1n, v2n = value(phi1_t, ngoal, fgoal), value(phi2_t, ngoal, fgoal)
            q = r + 0.98 * m * torch.min(v1n, v2n)
            adv = q - 0.5 * (value(phi1_t, goal, fgoal) + value(phi2_t, goal, fgoal))
            w = torch.where(adv >= 0, 0.5, 0.5)
            q1, q2 = r + 0.98 * m * v1n, r + 0.98 * m * v2n
        phi1_s = phi1(goal)
        v1 = -((phi1_s - phi1(fgoal)).pow(2).sum(1).clamp_min(1e-6).sqrt())
        v2 = value(phi2, goal, fgoal)
        phi_loss = (w * (q1 - v1).pow(2)).mean() + (w * (q2 - v2).pow(2)).mean()
        with torch.no_grad():
            mean = 0.995 * mean + 0.005 * phi1_s.mean(0)
            feat = phi1(ngoal) - mean
            # z mixing with the pseudo-inverse of the features' covariance (algorithms §4.5)
            z = math.sqrt(d) * F.normalize(torch.randn(n, d), dim=1)
            mix = torch.rand(n) < 0.5
            pinv = torch.linalg.pinv(feat.T @ feat / n)
            z[mix] = (math.sqrt(d) * F.normalize(feat[torch.randperm(n)] @ pinv, dim=1))[mix]
        if lean:
            mu = actor.mu(nobs, z)
        # ψ: TD on the centred cumulant with the min-Q target head (algorithms §4.4)
        with torch.no_grad():
            a_next = smooth(mu.detach(), 0.2 * torch.randn(n, ad)) if lean else actor(nobs, z, 0.2 * torch.randn(n, ad))
            t1, t2 = sf_t(nobs, a_next, z)
            first = ((t1 * z).sum(1) <= (t2 * z).sum(1)).float()[:, None]
            target = feat + 0.98 * (first * t1 + (1 - first) * t2)
        p1, p2 = sf(obs, act, z)
        sf_loss = F.mse_loss(p1, target) + F.mse_loss(p2, target)
        opt_sf.zero_grad(set_to_none=True)
        sf_loss.backward()
        clamped_step(opt_sf, sf.parameters())
        polyak(((phi1_t, phi1), (phi2_t, phi2)), tau=0.005)
        opt_phi.zero_grad(set_to_none=True)
        phi_loss.backward()
        clamped_step(opt_phi, phi_params)
        # actor (algorithms §4.6)
        a = smooth(mu, 0.2 * torch.randn(n, ad)) if lean else actor(nobs, z, 0.2 * torch.randn(n, ad))
        if lean:
            sf.requires_grad_(False)
        q1, q2 = sf(nobs, a, z)
        actor_loss = -torch.min((q1 * z).sum(1), (q2 * z).sum(1)).mean()
        opt_a.zero_grad(set_to_none=True)
        actor_loss.backward()
        sf.requires_grad_(True)
        clamped_step(opt_a, actor.parameters())
        polyak(((sf_t, sf),))

    return (timer or timed)(step, steps)


if __name__ == "__main__":
    main(bench, __doc__)
