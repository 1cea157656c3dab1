#!/usr/bin/env python3
"""FB's, FB-stack's, FB-M's (GRU in F, B and π) and HILP's training updates in PyTorch (float64), from
fbm's initial weights, batches and draws.

Reads tests/fixtures/step_inputs_{fb,fb_stack,fbm,hilp}.json (written by fbm: `cargo test --release --test suite
step_golden::write_step_inputs -- --ignored`) and writes tests/fixtures/step_golden_{fb,fb_stack,fbm,hilp}.json, which
tests/step_golden.rs compares both fbm engines against. FB-stack is the same update on stacked windows: F's
(s, a) input, the actor's s input and B's input are windows of (o, a) steps, F's and the actor's (s, z) input
the window's last observation, and its B ends in a ReLU before the normalisation.

The update is written here from docs/algorithms.md (algorithms §1–§2), with torch.nn layers, autograd and
torch.optim.Adam; nothing of fbm's is imported:
  - F(s, a, z): [pre_sa(s, a), pre_sz(s, z)] -> two heads Linear -> ReLU -> Linear; a preprocessor is
    Linear -> LayerNorm -> Tanh -> Linear -> ReLU. B(g): Linear -> LN -> Tanh -> Linear -> ReLU -> Linear,
    then sqrt(d) x / max(|x|, 1e-12). π(s, z) = tanh(head([pre_s(s), pre_sz(s, z)])).
  - z: the prior rows, with the masked rows replaced by B(g_perm(i)) of the online B, without gradient.
  - target: γ_i · min_k F̄_k(s', a', z) B̄(g')ᵀ, with a' = clamp(π(s', z) + clip(ε_target, ±0.3), ±(1 − 1e-6)).
  - FB loss per head: ½ Σ_{i≠j} (M_ij − target_ij)² / (N(N−1)) − mean_i M_ii; orthonormality
    Σ_{i≠j} C_ij² / (N(N−1)) − 2 mean_i C_ii with C = B(g') B(g')ᵀ.
  - one Adam step on F ∪ B after an element-wise gradient clamp to ±1; then the actor loss
    −mean_i min_k F_k(s', a_i, z_i)·z_i through the updated F, with a = π(s', z) + clip(ε_actor, ±0.3) and a
    straight-through clamp, and an Adam step on the actor alone (clamped the same); then Polyak τ on the targets.
Weights are converted from Burn's layout (Linear weight [in, out]; a module's Linear layers first, then its
LayerNorm) to torch's.

Usage: .venv-torch/bin/python scripts/make_step_golden.py   (pip install torch numpy)
"""
import json
import math
import os

import torch
from torch import nn

torch.set_default_dtype(torch.float64)
HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "tests", "fixtures")


def preprocessor(i, p, depth=1):
    """Linear -> LN -> Tanh, depth - 1 blocks Linear -> ReLU, then Linear -> ReLU (algorithms §1.2; FB-stack's
    window encoders have depth 3, algorithms §3)."""
    blocks = [m for _ in range(depth - 1) for m in (nn.Linear(p, p), nn.ReLU())]
    return nn.Sequential(nn.Linear(i, p), nn.LayerNorm(p, eps=1e-5), nn.Tanh(), *blocks, nn.Linear(p, p), nn.ReLU())


class GruEncoder(nn.Module):
    """FB-M's window encoder (algorithms §5.3): the preprocessor on every step of a window [N, L·step]
    (oldest first), torch.nn.GRU from a zero state, Linear(H → out) on the final hidden state, then ReLU where
    `relu` (F and π; not B)."""

    def __init__(self, step, p, hidden, out, relu):
        super().__init__()
        self.step, self.pre = step, preprocessor(step, p)
        self.gru = nn.GRU(p, hidden, batch_first=True)
        self.post = nn.Linear(hidden, out)
        self.relu = relu

    def forward(self, x):
        n = x.shape[0]
        e = self.pre(x.reshape(-1, self.step)).reshape(n, -1, self.pre[0].out_features)
        _, h = self.gru(e)
        y = self.post(h[0])
        return torch.relu(y) if self.relu else y

    def burn_order(self):
        g = self.gru
        return [*burn_order(self.pre), g.weight_ih_l0, g.bias_ih_l0, g.weight_hh_l0, g.bias_hh_l0,
                self.post.weight, self.post.bias]


def order(m):
    return m.burn_order() if hasattr(m, "burn_order") else burn_order(m)


def head(i, h, o):
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


class Forward(nn.Module):
    def __init__(self, sa_dim, od, d, p, h, depth, gru=None):
        super().__init__()
        self.sa = GruEncoder(*gru, p, True) if gru else preprocessor(sa_dim, p, depth)
        self.sz = preprocessor(od + d, p)
        self.h1, self.h2 = head(2 * p, h, d), head(2 * p, h, d)

    def forward(self, sa, s, z):
        x = torch.cat([self.sa(sa), self.sz(torch.cat([s, z], 1))], 1)
        return self.h1(x), self.h2(x)

    def burn_order(self):
        return [*order(self.sa), *burn_order(self.sz), *burn_order(self.h1), *burn_order(self.h2)]


class Backward(nn.Module):
    def __init__(self, gd, d, h, relu, gru=None):
        super().__init__()
        layers = [nn.Linear(gd, h), nn.LayerNorm(h, eps=1e-5), nn.Tanh(), nn.Linear(h, h), nn.ReLU(),
                  nn.Linear(h, d)]
        self.net = GruEncoder(*gru, d, relu) if gru else nn.Sequential(*layers, *([nn.ReLU()] if relu else []))
        self.d = d

    def forward(self, g):
        x = self.net(g)
        return math.sqrt(self.d) * x / x.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def burn_order(self):
        return order(self.net)


class Actor(nn.Module):
    def __init__(self, pi_dim, od, ad, d, p, h, depth, gru=None):
        super().__init__()
        self.s = GruEncoder(*gru, p, True) if gru else preprocessor(pi_dim, p, depth)
        self.sz = preprocessor(od + d, p)
        self.head = head(2 * p, h, ad)

    def forward(self, pi, s, z):
        return torch.tanh(self.head(torch.cat([self.s(pi), self.sz(torch.cat([s, z], 1))], 1)))

    def burn_order(self):
        return [*order(self.s), *burn_order(self.sz), *burn_order(self.head)]


def burn_order(seq):
    """A Sequential's parameters in Burn's visit order: every Linear (weight, bias), then the LayerNorm."""
    linears = [m for m in seq if isinstance(m, nn.Linear)]
    norms = [m for m in seq if isinstance(m, nn.LayerNorm)]
    return [p for m in linears + norms for p in (m.weight, m.bias)]


def load(module, tensors):
    params = module.burn_order()
    assert len(params) == len(tensors), (len(params), len(tensors))
    with torch.no_grad():
        for p, t in zip(params, tensors):
            v = torch.tensor(t["values"]).reshape(t["shape"])
            if v.dim() == 2:
                v = v.T  # Burn's [in, out] to torch's [out, in]
            assert tuple(v.shape) == tuple(p.shape), (v.shape, p.shape)
            p.copy_(v)


def dump(module):
    out = []
    for p in module.burn_order():
        v = p.detach()
        if v.dim() == 2:
            v = v.T
        out.append({"shape": list(v.shape), "values": v.reshape(-1).tolist()})
    return out


def grads(module):
    out = []
    for p in module.burn_order():
        g = p.grad.detach() if p.grad is not None else torch.zeros_like(p)
        if g.dim() == 2:
            g = g.T
        out.append({"shape": list(g.shape), "values": g.reshape(-1).tolist()})
    return out


def smooth(mu, eps, clip):
    x = mu + eps.clamp(-clip, clip)
    return x + (x.clamp(-1 + 1e-6, 1 - 1e-6) - x).detach()


def golden(name):
    with open(os.path.join(FIXTURES, f"step_inputs_{name}.json")) as f:
        inp = json.load(f)
    n, od, ad, d = inp["n"], inp["obs_dim"], inp["act_dim"], inp["z_dim"]
    sd, pd, gd = inp["sa_dim"], inp["pi_dim"], inp["b_dim"]
    depth = 3 if name == "fb_stack" else 1
    # widths from the shapes: F's first preprocessor bias [p], the heads' first Linear (F's and the actor's
    # fourth-last tensor, [2p, h]), B's first Linear [gd, bh]
    p, fh = inp["f"][1]["shape"][0], inp["f"][-8]["shape"][1]
    bh, ah = inp["b"][0]["shape"][1], inp["actor"][-4]["shape"][1]
    # FB-M: the GRU's width and which networks carry it are in the fixture (`memory`: on all, f_pi or b); every
    # window step is an (o, a) pair (B's: (g, a))
    memory = inp.get("memory") or {}
    on = memory.get("on")
    gru = (od + ad, p, memory["gru_dim"]) if memory else None
    fgru = gru if on in ("all", "f_pi") else None
    bgru = gru if on in ("all", "b") else None
    make_f = lambda: Forward(sd, od, d, p, fh, depth, fgru)
    make_b = lambda: Backward(gd, d, bh, inp["b_relu"], bgru)
    f, b, actor = make_f(), make_b(), Actor(pd, od, ad, d, p, ah, depth, fgru)
    load(f, inp["f"]), load(b, inp["b"]), load(actor, inp["actor"])
    f_t, b_t = make_f(), make_b()
    f_t.load_state_dict(f.state_dict()), b_t.load_state_dict(b.state_dict())
    lr, eps, clamp, tau = inp["lr"], inp["adam_epsilon"], inp["grad_clip"], inp["tau"]
    opt_fb = torch.optim.Adam(list(f.parameters()) + list(b.parameters()), lr=lr, eps=eps)
    opt_a = torch.optim.Adam(actor.parameters(), lr=lr, eps=eps)
    off = 1 - torch.eye(n)
    pairs = n * (n - 1)
    clip = inp["actor_noise_clip"]
    steps = []
    for s in inp["steps"]:
        t = lambda k, w: torch.tensor(s[k]).reshape(n, w)
        obs, sa, next_obs = t("obs", od), t("sa", sd), t("next_obs", od)
        prefix, next_pi = t("next_sa_prefix", sd - ad), t("next_pi", pd)
        goal, next_goal = t("goal", gd), t("next_goal", gd)
        gamma = inp["discount"] * torch.tensor(s["discount"]).reshape(n, 1)
        z = t("z_prior", d).clone()
        with torch.no_grad():
            b_mix = b(goal[torch.tensor(s["perm"])])
            mix = torch.tensor(s["mix"])
            z[mix] = b_mix[mix]
            a_next = smooth(actor(next_pi, next_obs, z), t("target_noise", ad), clip)
            tf1, tf2 = f_t(torch.cat([prefix, a_next], 1), next_obs, z)
            tb = b_t(next_goal)
            target = gamma * torch.minimum(tf1 @ tb.T, tf2 @ tb.T)
        f1, f2 = f(sa, obs, z)
        bn = b(next_goal)
        fb, diag_sum, off_sum = 0, 0.0, 0.0
        for fk in (f1, f2):
            m = fk @ bn.T
            off_k = 0.5 * ((m - target).pow(2) * off).sum() / pairs
            diag_k = m.diagonal().mean()
            fb = fb + off_k - diag_k
            diag_sum, off_sum = diag_sum + diag_k.item(), off_sum + off_k.item()
        c = bn @ bn.T
        ortho_off = (c.pow(2) * off).sum() / pairs
        ortho = ortho_off - 2 * c.diagonal().mean()
        opt_fb.zero_grad(set_to_none=True)
        (fb + inp["ortho_coef"] * ortho).backward()
        grad_f, grad_b = grads(f), grads(b)
        clamped_step(opt_fb, list(f.parameters()) + list(b.parameters()), clamp)

        a = smooth(actor(next_pi, next_obs, z.detach()), t("actor_noise", ad), clip)
        q1, q2 = f(torch.cat([prefix, a], 1), next_obs, z.detach())
        actor_loss = -torch.minimum((q1 * z).sum(1), (q2 * z).sum(1)).mean()
        opt_a.zero_grad(set_to_none=True)
        actor_loss.backward()
        clamped_step(opt_a, actor.parameters(), clamp)
        f.zero_grad(set_to_none=True)
        polyak(f_t, f, tau), polyak(b_t, b, tau)
        steps.append({
            "metrics": {"fb_loss": fb.item(), "fb_diag": diag_sum, "fb_offdiag": off_sum,
                        "ortho_loss": ortho.item(), "ortho_offdiag": ortho_off.item(),
                        "actor_loss": actor_loss.item()},
            "grad_f": grad_f, "grad_b": grad_b,
            "weights": {"f": dump(f), "b": dump(b), "actor": dump(actor), "f_target": dump(f_t),
                        "b_target": dump(b_t)},
        })
        print(f"{name} step {len(steps) - 1}: fb {fb.item():.6f} ortho {ortho.item():.6f} "
              f"actor {actor_loss.item():.6f}")
    path = os.path.join(FIXTURES, f"step_golden_{name}.json")
    with open(path, "w") as f_out:
        json.dump({"torch": torch.__version__, "dtype": "float64", "steps": steps}, f_out)
    print(f"wrote {path}")


class Phi(nn.Module):
    """φ(g): Linear -> LN -> Tanh -> Linear -> ReLU -> Linear, unnormalised (algorithms §4.1, the decisions table)."""

    def __init__(self, gd, d, h):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(gd, h), nn.LayerNorm(h, eps=1e-5), nn.Tanh(), nn.Linear(h, h),
                                 nn.ReLU(), nn.Linear(h, d))

    def forward(self, g):
        return self.net(g)

    def burn_order(self):
        return burn_order(self.net)


def value(phi_s, phi_g):
    """V(s, g) = −sqrt(max(|φ(s) − φ(g)|², 1e-6)), [N, 1]."""
    return -(phi_s - phi_g).pow(2).sum(1, keepdim=True).clamp_min(1e-6).sqrt()


def polyak(target, online, tau):
    with torch.no_grad():
        for pt, ps in zip(target.parameters(), online.parameters()):
            pt.mul_(1 - tau).add_(tau * ps)


def clamped_step(opt, params, clamp):
    for q in params:
        q.grad.clamp_(-clamp, clamp)
    opt.step()


def hilp_golden(name="hilp"):
    """HILP's update (algorithms §4.3-§4.8, in algorithms §4.8's order): the value loss on the two φs with targets from
    the target φs; the cumulant φ_1(s') − φ̄ with φ̄ from before this update, then φ̄'s update with φ_1(s); z
    mixing by the features' pseudo-inverse second moment; the ψ loss and step; the φ targets' Polyak step, then
    φ's step; the actor loss through the updated ψ and its step; ψ's target's Polyak step."""
    with open(os.path.join(FIXTURES, f"step_inputs_{name}.json")) as f:
        inp = json.load(f)
    n, od, ad, d = inp["n"], inp["obs_dim"], inp["act_dim"], inp["z_dim"]
    p, fh = inp["psi"][1]["shape"][0], inp["psi"][-8]["shape"][1]
    ph, ah = inp["phi1"][0]["shape"][1], inp["actor"][-4]["shape"][1]
    # HILP-M (`memory` in the fixture): φ is B's GRU encoder over (g, a) windows, unnormalised; ψ and π are
    # FB-M's F and actor over (o, a) windows
    memory = inp.get("memory")
    gru = (od + ad, p, memory["gru_dim"]) if memory else None
    sd, pd, gd = (inp["sa_dim"], inp["pi_dim"], inp["b_dim"]) if memory else (od + ad, od, od)
    make_phi = (lambda: GruEncoder(*gru, d, False)) if memory else (lambda: Phi(gd, d, ph))
    make_psi = lambda: Forward(sd, od, d, p, fh, 1, gru)
    phi1, phi2 = make_phi(), make_phi()
    psi, actor = make_psi(), Actor(pd, od, ad, d, p, ah, 1, gru)
    load(phi1, inp["phi1"]), load(phi2, inp["phi2"]), load(psi, inp["psi"]), load(actor, inp["actor"])
    phi1_t, phi2_t, psi_t = make_phi(), make_phi(), make_psi()
    for t, o in ((phi1_t, phi1), (phi2_t, phi2), (psi_t, psi)):
        t.load_state_dict(o.state_dict())
    mean = torch.tensor(inp["running_mean"])
    eps, clamp = inp["adam_epsilon"], inp["grad_clip"]
    opt_phi = torch.optim.Adam(list(phi1.parameters()) + list(phi2.parameters()), lr=inp["phi_lr"], eps=eps)
    opt_psi = torch.optim.Adam(psi.parameters(), lr=inp["lr"], eps=eps)
    opt_a = torch.optim.Adam(actor.parameters(), lr=inp["lr"], eps=eps)
    gamma_h, tau_e, clip = inp["phi_discount"], inp["expectile"], inp["actor_noise_clip"]
    steps = []
    for s in inp["steps"]:
        t = lambda k, w: torch.tensor(s[k]).reshape(n, w)
        obs, sa, next_obs = t("obs", od), t("sa", sd), t("next_obs", od)
        prefix, next_pi = t("next_sa_prefix", sd - ad), t("next_pi", pd)
        g_s, g_next, g_plus = t("goal", gd), t("next_goal", gd), t("future_goal", gd)
        reached = torch.tensor(s["reached"]).reshape(n, 1)
        gamma = inp["discount"] * torch.tensor(s["discount"]).reshape(n, 1)

        # the value loss (algorithms §4.3)
        with torch.no_grad():
            reward, not_done = reached - 1, 1 - reached
            v_s, v_next = [], []
            for phi_t in (phi1_t, phi2_t):
                g = phi_t(g_plus)
                v_s.append(value(phi_t(g_s), g))
                v_next.append(value(phi_t(g_next), g))
            q = reward + gamma_h * not_done * torch.minimum(v_next[0], v_next[1])
            adv = q - (v_s[0] + v_s[1]) / 2
            weight = torch.where(adv >= 0, tau_e, 1 - tau_e)
            q_k = [reward + gamma_h * not_done * v for v in v_next]
        phi1_s = phi1(g_s)
        v1 = value(phi1_s, phi1(g_plus))
        v2 = value(phi2(g_s), phi2(g_plus))
        phi_loss = (weight * (q_k[0] - v1).pow(2)).mean() + (weight * (q_k[1] - v2).pow(2)).mean()

        # cumulant, running mean, z (algorithms §4.4, §4.5, §4.8)
        with torch.no_grad():
            features = phi1(g_next) - mean
            mean = (1 - inp["mean_rate"]) * mean + inp["mean_rate"] * phi1_s.mean(0)
            z = t("z_prior", d).clone()
            pinv = torch.linalg.pinv(features.T @ features / n, hermitian=True)
            for i in range(n):
                if s["mix"][i]:
                    w = features[s["perm"][i]] @ pinv
                    z[i] = math.sqrt(d) * w / w.norm().clamp_min(1e-12)

        # the ψ loss (algorithms §4.4): the target head with the smaller ψ̄·z, row by row
        with torch.no_grad():
            a_next = smooth(actor(next_pi, next_obs, z), t("target_noise", ad), clip)
            t1, t2 = psi_t(torch.cat([prefix, a_next], 1), next_obs, z)
            first = ((t1 * z).sum(1, keepdim=True) <= (t2 * z).sum(1, keepdim=True)).double()
            target = features + gamma * (first * t1 + (1 - first) * t2)
        psi1, psi2 = psi(sa, obs, z)
        sf_loss = (psi1 - target).pow(2).mean() + (psi2 - target).pow(2).mean()
        opt_psi.zero_grad(set_to_none=True)
        sf_loss.backward()
        clamped_step(opt_psi, psi.parameters(), clamp)

        polyak(phi1_t, phi1, inp["phi_tau"]), polyak(phi2_t, phi2, inp["phi_tau"])
        opt_phi.zero_grad(set_to_none=True)
        phi_loss.backward()
        clamped_step(opt_phi, list(phi1.parameters()) + list(phi2.parameters()), clamp)

        a = smooth(actor(next_pi, next_obs, z), t("actor_noise", ad), clip)
        q1, q2 = psi(torch.cat([prefix, a], 1), next_obs, z)
        actor_loss = -torch.minimum((q1 * z).sum(1), (q2 * z).sum(1)).mean()
        opt_a.zero_grad(set_to_none=True)
        actor_loss.backward()
        clamped_step(opt_a, actor.parameters(), clamp)
        psi.zero_grad(set_to_none=True)
        polyak(psi_t, psi, inp["tau"])
        steps.append({
            "metrics": {"phi_loss": phi_loss.item(), "phi_v": v1.mean().item(), "phi_adv": adv.mean().item(),
                        "sf_loss": sf_loss.item(), "actor_loss": actor_loss.item()},
            "running_mean": mean.tolist(),
            "weights": {"phi1": dump(phi1), "phi2": dump(phi2), "phi1_target": dump(phi1_t),
                        "phi2_target": dump(phi2_t), "psi": dump(psi), "psi_target": dump(psi_t),
                        "actor": dump(actor)},
        })
        print(f"{name} step {len(steps) - 1}: phi {phi_loss.item():.6f} sf {sf_loss.item():.6f} "
              f"actor {actor_loss.item():.6f} mixed {sum(s['mix'])} reached {int(reached.sum())}")
    path = os.path.join(FIXTURES, f"step_golden_{name}.json")
    with open(path, "w") as f_out:
        json.dump({"torch": torch.__version__, "dtype": "float64", "steps": steps}, f_out)
    print(f"wrote {path}")


def main():
    for name in ("fb", "fb_stack", "fbm", "fbm_f_pi", "fbm_b"):
        golden(name)
    hilp_golden("hilp")
    hilp_golden("hilp_m")


if __name__ == "__main__":
    main()
