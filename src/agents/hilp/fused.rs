//! HILP's training step on the fused CPU engine (`--backend fused`): the same networks, losses, Adam and
//! Polyak updates as [`HilpAgent::step`] (algorithms §4), composed from FB's fused networks (φ is B's
//! trunk without the normalisation, ψ is F, the actor is FB's) with the backward pass spelled out.
//!
//! Each optimiser's parameters live in one buffer in Burn's visit order (φ_1 ∪ φ_2, ψ, the actor), so the
//! engine converts losslessly to and from a `HilpAgent` (weights, targets, the three Adam states and φ̄);
//! `tests/hilp.rs` checks steps of each against the other.

use burn::module::AutodiffModule;
use burn::optim::Optimizer;
use burn::tensor::backend::AutodiffBackend;

use super::{
    HilpAgent, HilpConfig, HilpInputs, HilpMetrics, PhiNets, centred, expectile_weight, mix_z,
    update_mean,
};
use crate::agents::core::fused::{ActorNet, ActorStep, BNet, FNet, smoothed};
use crate::agents::core::nets::{Actor, ForwardMap, Inputs};
use crate::agents::core::step::StepNoise;
use crate::nn::adam;
use crate::nn::fused::burn_io::{adam_from_burn, adam_to_burn, buffer, parameters, scatter};
use crate::nn::fused::kernels::concat_rows as cat;
use crate::nn::fused::layers::{ParamIndex, two_mut};
use crate::nn::fused::memory::{InputGrad, Keep, PassOptions};
use crate::nn::fused::optim::{Adam, polyak};

/// `V = −√max(‖a − b‖², 1e-6)` of two rows and `∂V/∂a` (`∂V/∂b` is its negative; zero below the clamp).
fn value_grad(a: &[f32], b: &[f32]) -> (f32, Vec<f32>) {
    let sq: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let r = sq.max(1e-6).sqrt();
    let grad = if sq > 1e-6 {
        a.iter().zip(b).map(|(x, y)| -(x - y) / r).collect()
    } else {
        vec![0.0; a.len()]
    };
    (-r, grad)
}

/// Rows `[a; b; …]` stacked: one forward pass of a network over several batches of inputs.
fn stack(parts: &[&[f32]]) -> Vec<f32> {
    parts.concat()
}

/// The engine: φ_1 ∪ φ_2 with their targets and Adam, ψ with its target and Adam, the actor with its Adam,
/// and the running mean φ̄.
pub struct FusedHilp {
    pub cfg: HilpConfig,
    inputs: Inputs,
    obs_dim: usize,
    act_dim: usize,
    phi1: BNet,
    phi2: BNet,
    sf_net: FNet,
    actor: ActorNet,
    phi_ix: ParamIndex,
    sf_ix: ParamIndex,
    actor_ix: ParamIndex,
    phi: Vec<f32>,
    phi_target: Vec<f32>,
    phi_g: Vec<f32>,
    phi_adam: Adam,
    sf: Vec<f32>,
    sf_target: Vec<f32>,
    sf_g: Vec<f32>,
    sf_adam: Adam,
    actor_p: Vec<f32>,
    actor_g: Vec<f32>,
    actor_adam: Adam,
    running_mean: Vec<f32>,
}

impl FusedHilp {
    /// The engine holding exactly an agent's weights, targets, Adam states and running mean.
    pub fn from_agent<B: AutodiffBackend>(agent: &HilpAgent<B>) -> Self {
        let cfg = agent.cfg;
        let (p, d) = (cfg.archi.preprocessor_dim, cfg.archi.z_dim);
        let (phi, sf, actor) = (agent.phi.valid(), agent.sf.valid(), agent.actor.valid());
        let (phi_ix, sf_ix, actor_ix) = (
            ParamIndex::of(&phi),
            ParamIndex::of(&sf),
            ParamIndex::of(&actor),
        );
        let norm = cfg.phi_norm.then_some(d);
        FusedHilp {
            cfg,
            inputs: agent.inputs,
            obs_dim: agent.obs_dim,
            act_dim: agent.act_dim,
            phi1: BNet::trunk(&phi.phi1.enc, &phi_ix, norm),
            phi2: BNet::trunk(&phi.phi2.enc, &phi_ix, norm),
            sf_net: FNet::from_burn(&sf, &sf_ix, p),
            actor: ActorNet::from_burn(&actor, &actor_ix, p),
            phi_target: buffer(&agent.phi_target, &phi_ix, "φ target"),
            sf_target: buffer(&agent.sf_target, &sf_ix, "ψ target"),
            phi_g: vec![0.0; phi_ix.len],
            sf_g: vec![0.0; sf_ix.len],
            actor_g: vec![0.0; actor_ix.len],
            phi_adam: adam_from_burn::<B, PhiNets<B>>(
                &agent.phi_optim.to_record(),
                &phi_ix,
                cfg.phi_adam(),
            ),
            sf_adam: adam_from_burn::<B, ForwardMap<B>>(
                &agent.sf_optim.to_record(),
                &sf_ix,
                cfg.adam(),
            ),
            actor_adam: adam_from_burn::<B, Actor<B>>(
                &agent.actor_optim.to_record(),
                &actor_ix,
                cfg.adam(),
            ),
            phi: parameters(&phi),
            sf: parameters(&sf),
            actor_p: parameters(&actor),
            running_mean: agent.running_mean.clone(),
            phi_ix,
            sf_ix,
            actor_ix,
        }
    }

    /// Writes the engine's state into `agent` (same architecture).
    pub fn export_into<B: AutodiffBackend>(&self, agent: &mut HilpAgent<B>) {
        let dev = agent.device.clone();
        // the same layouts, with the receiving agent's parameter ids (which its Adam records are keyed by)
        let phi_ix = ParamIndex::of(&agent.phi.valid());
        let sf_ix = ParamIndex::of(&agent.sf.valid());
        let actor_ix = ParamIndex::of(&agent.actor.valid());
        assert_eq!(
            (phi_ix.len, sf_ix.len, actor_ix.len),
            (self.phi_ix.len, self.sf_ix.len, self.actor_ix.len),
            "another architecture"
        );
        agent.phi = scatter(agent.phi.clone(), &self.phi);
        agent.phi_target = scatter(agent.phi_target.clone(), &self.phi_target);
        agent.sf = scatter(agent.sf.clone(), &self.sf);
        agent.sf_target = scatter(agent.sf_target.clone(), &self.sf_target);
        agent.actor = scatter(agent.actor.clone(), &self.actor_p);
        agent.running_mean.clone_from(&self.running_mean);
        let cfg = self.cfg;
        let phi_optim = std::mem::replace(&mut agent.phi_optim, adam(&cfg.phi_adam()));
        agent.phi_optim =
            phi_optim.load_record(adam_to_burn::<B, PhiNets<B>>(&self.phi_adam, &phi_ix, &dev));
        let sf_optim = std::mem::replace(&mut agent.sf_optim, adam(&cfg.adam()));
        agent.sf_optim = sf_optim.load_record(adam_to_burn::<B, ForwardMap<B>>(
            &self.sf_adam,
            &sf_ix,
            &dev,
        ));
        let actor_optim = std::mem::replace(&mut agent.actor_optim, adam(&cfg.adam()));
        agent.actor_optim = actor_optim.load_record(adam_to_burn::<B, Actor<B>>(
            &self.actor_adam,
            &actor_ix,
            &dev,
        ));
    }

    /// One training step, the same as `HilpAgent::step` (algorithms §4.8's order): φ's value targets and its loss
    /// gradient, z and the cumulant from φ̄ of before this step, ψ's target and its loss gradient and step,
    /// φ's target and step, the actor's update through the updated ψ, ψ's target.
    pub fn step(&mut self, x: &HilpInputs, noise: &StepNoise) -> HilpMetrics {
        let cfg = self.cfg;
        let b = &x.fb;
        let (n, d) = (x.reached.len(), cfg.archi.z_dim);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let sd = self.inputs.sa_dim(od, ad);
        assert_eq!(n, cfg.batch_size, "batch of the wrong size");
        let mut m = HilpMetrics::default();

        let targets = self.value_targets(x);
        m.phi_adv = targets.adv_mean;
        let (phi_loss, phi_v, phi1_s) = self.value_loss_grad(x, &targets);
        m.phi_loss = phi_loss;
        m.phi_v = phi_v;

        // z mixing and the cumulant φ(s') − φ̄ read φ̄ from before this step's update (algorithms §4.8)
        let features = centred(
            &self
                .phi1
                .output(&self.phi, b.next_goal.clone(), n, PassOptions::NONE),
            &self.running_mean,
        ); // [N, d], the online φ_1 before its step
        update_mean(&mut self.running_mean, &phi1_s, cfg.mean_rate);
        let z = mix_z(&features, noise, d);

        // ψ. The actor is not updated before its own loss, so its forward pass at (s', z) serves the
        // target action and the actor loss.
        let clip = cfg.actor_noise_clip as f32;
        let ac = self.actor.forward(
            &self.actor_p,
            b.next_pi.clone(),
            &b.next_obs,
            &z,
            n,
            PassOptions::NONE,
        );
        let target = self.sf_target_of(
            x,
            &z,
            &features,
            &smoothed(&ac.mu, &noise.target_noise, clip),
        );
        m.sf_loss = self.sf_loss_grad(x, &z, &target);
        self.sf_adam.step(&mut self.sf, &mut self.sf_g);

        // φ: targets towards the online φs before the step (the reference updates them inside the loss)
        polyak(&mut self.phi_target, &self.phi, cfg.phi_tau as f32);
        self.phi_adam.step(&mut self.phi, &mut self.phi_g);

        // actor: −mean min_k ψ_k(s', a, z)·z with the updated ψ
        let parts = ActorStep {
            f: &self.sf_net,
            f_weights: &self.sf,
            actor: &self.actor,
            sa_dim: sd,
            act_dim: ad,
            clip,
            f_pass: PassOptions::NONE,
        };
        m.actor_loss = parts.update(
            &mut self.actor_p,
            &mut self.actor_g,
            &mut self.actor_adam,
            &ac,
            b,
            &z,
            &noise.actor_noise,
        );
        m.q = -m.actor_loss;

        polyak(&mut self.sf_target, &self.sf, cfg.tau as f32);
        m
    }

    /// φ's value targets (algorithms §4.3): the target φs over [s; s'; g⁺] in one pass each, the TD targets
    /// q_k = r + (1 − done) γ_H V̄_k(s', g⁺) and the expectile weights of the advantage
    /// q − (V̄_1(s, g⁺) + V̄_2(s, g⁺)) / 2 with q from min_k V̄_k(s', g⁺).
    fn value_targets(&self, x: &HilpInputs) -> ValueTargets {
        let (b, cfg) = (&x.fb, self.cfg);
        let (n, d) = (x.reached.len(), cfg.archi.z_dim);
        let gamma_h = cfg.phi_discount as f32;
        let all = stack(&[&b.goal, &b.next_goal, &x.future_goal]);
        let target_values = |net: &BNet| {
            let e = net.output(&self.phi_target, all.clone(), 3 * n, PassOptions::NONE); // [3N, d]
            let row = |k: usize, i: usize| &e[(k * n + i) * d..(k * n + i + 1) * d];
            let v_s: Vec<f32> = (0..n).map(|i| value_grad(row(0, i), row(2, i)).0).collect();
            let v_next: Vec<f32> = (0..n).map(|i| value_grad(row(1, i), row(2, i)).0).collect();
            (v_s, v_next)
        };
        let ((v1_s, v1_next), (v2_s, v2_next)) =
            rayon::join(|| target_values(&self.phi1), || target_values(&self.phi2));
        let reward: Vec<f32> = x.reached.iter().map(|e| e - 1.0).collect();
        let not_done: Vec<f32> = x.reached.iter().map(|e| 1.0 - e).collect();
        let (mut q1, mut q2, mut weight) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let mut adv_sum = 0.0f64;
        for i in 0..n {
            let next_v = v1_next[i].min(v2_next[i]);
            let q = reward[i] + not_done[i] * next_v * gamma_h;
            let adv = q - (v1_s[i] + v2_s[i]) * 0.5;
            adv_sum += adv as f64;
            weight[i] = expectile_weight(adv, cfg.expectile);
            q1[i] = reward[i] + not_done[i] * v1_next[i] * gamma_h;
            q2[i] = reward[i] + not_done[i] * v2_next[i] * gamma_h;
        }
        ValueTargets {
            q1,
            q2,
            weight,
            adv_mean: (adv_sum / n as f64) as f32,
        }
    }

    /// The online φs over [s; g⁺], the two side by side: the loss Σ_k mean_i w_i (q_k,i − V_k(s_i, g⁺_i))²
    /// and its gradient into `phi_g`. Returns (loss, mean V_1, φ_1(s) `[N·d]`).
    fn value_loss_grad(&mut self, x: &HilpInputs, t: &ValueTargets) -> (f32, f32, Vec<f32>) {
        let b = &x.fb;
        let (n, d) = (x.reached.len(), self.cfg.archi.z_dim);
        let nd = n * d;
        let s_goal = stack(&[&b.goal, &x.future_goal]);
        let weights = &self.phi;
        let weight = &t.weight;
        let online = |net: &BNet, q: &[f32], g_own: &mut [f32]| {
            let c = net.forward(weights, s_goal.clone(), 2 * n, PassOptions::NONE);
            let mut dy = vec![0.0f32; 2 * nd];
            let (mut loss, mut v_sum) = (0.0f64, 0.0f64);
            for i in 0..n {
                let (v, dv_ds) = value_grad(&c.out[i * d..(i + 1) * d], &c.out[nd + i * d..][..d]);
                let err = q[i] - v;
                loss += (weight[i] * err * err) as f64;
                v_sum += v as f64;
                let dl_dv = -2.0 * weight[i] * err / n as f32;
                for j in 0..d {
                    dy[i * d + j] = dl_dv * dv_ds[j];
                    dy[nd + i * d + j] = -dl_dv * dv_ds[j];
                }
            }
            net.backward_in(weights, g_own, &c, &dy, 2 * n);
            ((loss / n as f64) as f32, (v_sum / n as f64) as f32, c.out)
        };
        let (phi1, phi2) = (&self.phi1, &self.phi2);
        let (g1, g2) = two_mut(&mut self.phi_g, phi1.range(), phi2.range());
        let ((loss1, v1, mut out1), (loss2, _, _)) =
            rayon::join(|| online(phi1, &t.q1, g1), || online(phi2, &t.q2, g2));
        out1.truncate(nd);
        (loss1 + loss2, v1, out1)
    }

    /// ψ's target (algorithms §4.4): φ(s') − φ̄ + γ ψ̄*(s', a', z), ψ̄* the target head with the smaller ψ̄_k·z,
    /// a' the smoothed action `a_next` at (s', z). `[N·d]`.
    fn sf_target_of(
        &self,
        x: &HilpInputs,
        z: &[f32],
        features: &[f32],
        a_next: &[f32],
    ) -> Vec<f32> {
        let b = &x.fb;
        let (n, d) = (x.reached.len(), self.cfg.archi.z_dim);
        let (od, ad) = (self.obs_dim, self.act_dim);
        let sd = self.inputs.sa_dim(od, ad);
        let next_sa = cat(&b.next_sa_prefix, sd - ad, a_next, ad);
        let tf = self.sf_net.forward(
            &self.sf_target,
            next_sa,
            &b.next_obs,
            z,
            n,
            Keep::Nothing,
            PassOptions::NONE,
        );
        let mut target = vec![0.0f32; n * d];
        for i in 0..n {
            let head = if dot_z(&tf.h1.out, z, i, d) <= dot_z(&tf.h2.out, z, i, d) {
                &tf.h1.out
            } else {
                &tf.h2.out
            };
            let g = b.discount[i] * self.cfg.discount as f32;
            for j in 0..d {
                target[i * d + j] = features[i * d + j] + g * head[i * d + j];
            }
        }
        target
    }

    /// ψ's loss on (s, a, z) against `target` (`q_loss`: on ψ·z; else on every entry), both heads, and
    /// its gradient into `sf_g`. Returns the loss.
    fn sf_loss_grad(&mut self, x: &HilpInputs, z: &[f32], target: &[f32]) -> f32 {
        let b = &x.fb;
        let (n, d) = (x.reached.len(), self.cfg.archi.z_dim);
        let nd = n * d;
        let fc = self.sf_net.forward(
            &self.sf,
            b.sa.clone(),
            &b.obs,
            z,
            n,
            Keep::All,
            PassOptions::NONE,
        );
        let (mut d1, mut d2) = (vec![0.0f32; nd], vec![0.0f32; nd]);
        let mut sf_loss = 0.0f64;
        for (psi, dpsi) in [(&fc.h1.out, &mut d1), (&fc.h2.out, &mut d2)] {
            if self.cfg.q_loss {
                for i in 0..n {
                    let e = dot_z(psi, z, i, d) - dot_z(target, z, i, d);
                    sf_loss += (e * e) as f64 / n as f64;
                    for j in 0..d {
                        dpsi[i * d + j] = 2.0 * e * z[i * d + j] / n as f32;
                    }
                }
            } else {
                for k in 0..nd {
                    let e = psi[k] - target[k];
                    sf_loss += (e * e) as f64 / nd as f64;
                    dpsi[k] = 2.0 * e / nd as f32;
                }
            }
        }
        self.sf_net.backward(
            &self.sf,
            Some(&mut self.sf_g),
            &fc,
            d1,
            d2,
            n,
            InputGrad::None,
        );
        sf_loss as f32
    }
}

/// φ's TD targets for each head and the expectile weights of one batch ([`FusedHilp::value_targets`]).
struct ValueTargets {
    q1: Vec<f32>,
    q2: Vec<f32>,
    weight: Vec<f32>,
    /// The mean advantage (the `hilp/phi_adv` metric).
    adv_mean: f32,
}

/// Row `i` of `f [N·d]` dotted with row `i` of `z`.
fn dot_z(f: &[f32], z: &[f32], i: usize, d: usize) -> f32 {
    f[i * d..(i + 1) * d]
        .iter()
        .zip(&z[i * d..(i + 1) * d])
        .map(|(a, b)| a * b)
        .sum()
}
