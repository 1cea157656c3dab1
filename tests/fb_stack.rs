//! FB-stack (algorithms §3): the stacked network inputs against a direct per-index construction from the
//! dataset, and the evaluation's sliding windows against the training windows at the same time step.

use crate::common;

use burn::backend::{Autodiff, NdArray};
use fbm::agents::core::nets::{Archi, Inputs, StackConfig};
use fbm::agents::core::policy::ActorWindows;
use fbm::agents::core::step::StepInputs;
use fbm::agents::fb::{FbAgent, FbConfig};
use fbm::collect::Collector;
use fbm::collect::random::collect;
use fbm::data::Dataset;
use fbm::data::sampler::{
    Padding, TransitionIdx, WindowBatch, WindowSpec, gather_windows, plan_windows,
};
use fbm::data::views::Views;
use fbm::env::{Domain, Dynamics, Occlusion};
use rand::SeedableRng;
use rand::rngs::StdRng;

fn dataset() -> Dataset {
    collect(
        Domain::Cheetah,
        Collector::Random,
        2,
        5,
        Dynamics::default(),
        &|| {},
    )
    .unwrap()
}

/// `[o_k, a_m]` read straight from the episode, with zeros (or `o_0` and the zero action) before its start.
fn pair(ds: &Dataset, view: &[f32], e: usize, k: isize, m: isize, padding: Padding) -> Vec<f32> {
    let (od, ad, start) = (ds.meta.obs_dim, ds.meta.act_dim, ds.episode_starts[e]);
    let mut out = match (k < 0, padding) {
        (true, Padding::Zeros) => vec![0.0; od],
        (true, Padding::RepeatFirst) => view[start * od..][..od].to_vec(),
        (false, _) => view[(start + k as usize) * od..][..od].to_vec(),
    };
    // a_m is stored action row m + 1; row 0 is the dummy zero action
    let row = start + (m + 1).max(0) as usize;
    match (m < 0, padding) {
        (true, Padding::Zeros) => out.extend(std::iter::repeat_n(0.0, ad)),
        _ => out.extend_from_slice(ds.action_row(row)),
    }
    out
}

/// The window of pairs `[o_k, a_{k + shift}]` for `k = last - len + 1 ..= last`, flattened oldest first.
#[allow(clippy::too_many_arguments)]
fn window(
    ds: &Dataset,
    view: &[f32],
    e: usize,
    last: isize,
    len: usize,
    shift: isize,
    padding: Padding,
) -> Vec<f32> {
    (0..len as isize)
        .flat_map(|i| {
            let k = last - len as isize + 1 + i;
            pair(ds, view, e, k, k + shift, padding)
        })
        .collect()
}

#[test]
fn stacked_inputs_match_a_direct_construction() {
    let _serial = common::serial();
    let ds = dataset();
    let views = Views::new(
        &ds,
        Occlusion::Noisy { std: 0.3 },
        Occlusion::Flickering { p: 0.4 },
        3,
    );
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let (f, g) = (views.f.obs(&ds), views.b.obs(&ds));
    for padding in [Padding::Zeros, Padding::RepeatFirst] {
        for (l, l_b) in [(4, 4), (3, 5), (1, 1)] {
            // the episode edges and random indices
            let mut plan: Vec<TransitionIdx> = [1, 2, 3, 4, 5, 999]
                .iter()
                .map(|&j| TransitionIdx { episode: 1, j })
                .collect();
            plan.extend(plan_windows(&ds, 50, &mut StdRng::seed_from_u64(l as u64)));
            let mut w = WindowBatch::default();
            gather_windows(&ds, &views, WindowSpec { l, l_b, padding }, &plan, &mut w);
            let x = StepInputs::windows(
                &w,
                Inputs::Stack(StackConfig {
                    l,
                    l_b,
                    padding,
                    ..StackConfig::default()
                }),
                od,
                ad,
                od,
            );
            let (sd, pd, bd) = (l * (od + ad), l * (od + ad), l_b * (od + ad));
            for (i, p) in plan.iter().enumerate() {
                let (e, t) = (p.episode, p.j as isize - 1);
                let ctx = format!("{padding:?} L={l} L_B={l_b} episode {e} j {}", p.j);
                let row = |v: &[f32], dim: usize| v[i * dim..(i + 1) * dim].to_vec();
                let o = |view: &[f32], k: isize| {
                    view[(ds.episode_starts[e] + k as usize) * od..][..od].to_vec()
                };
                assert_eq!(row(&x.obs, od), o(f, t), "{ctx} obs");
                assert_eq!(row(&x.next_obs, od), o(f, t + 1), "{ctx} next_obs");
                assert_eq!(
                    row(&x.sa, sd),
                    window(&ds, f, e, t, l, 0, padding),
                    "{ctx} sa"
                );
                let next = window(&ds, f, e, t + 1, l, 0, padding);
                assert_eq!(
                    row(&x.next_sa_prefix, sd - ad),
                    next[..sd - ad],
                    "{ctx} next_sa_prefix"
                );
                assert_eq!(
                    row(&x.next_pi, pd),
                    window(&ds, f, e, t + 1, l, -1, padding),
                    "{ctx} next_pi"
                );
                assert_eq!(
                    row(&x.goal, bd),
                    window(&ds, g, e, t, l_b, 0, padding),
                    "{ctx} goal"
                );
                assert_eq!(
                    row(&x.next_goal, bd),
                    window(&ds, g, e, t + 1, l_b, 0, padding),
                    "{ctx} next_goal"
                );
            }
        }
    }
}

/// Replaying a dataset episode through the evaluation's sliding windows gives, at every step τ, exactly the
/// actor input that training built for the window ending at o_τ.
#[test]
fn evaluation_windows_are_the_training_windows() {
    let _serial = common::serial();
    let ds = dataset();
    let views = Views::truth();
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let e = 1;
    let start = ds.episode_starts[e];
    let obs = |k: usize| ds.obs[(start + k) * od..][..od].to_vec();
    for padding in [Padding::Zeros, Padding::RepeatFirst] {
        let cfg = StackConfig {
            l: 4,
            l_b: 4,
            padding,
            b_relu: false,
        };
        let plan: Vec<TransitionIdx> = (1..ds.episode_len(e))
            .map(|j| TransitionIdx { episode: e, j })
            .collect();
        let mut w = WindowBatch::default();
        gather_windows(&ds, &views, cfg.window(), &plan, &mut w);
        let inputs = StepInputs::windows(&w, Inputs::Stack(cfg), od, ad, od);
        let (train, train_t) = (inputs.next_pi.clone(), inputs.next_t());
        let pd = cfg.l * (od + ad);
        let mut windows = ActorWindows::new(cfg.l, cfg.padding, &obs(0), od, ad);
        assert_eq!(
            windows.input(),
            window(&ds, views.f.obs(&ds), e, 0, cfg.l, -1, padding),
            "{padding:?} τ = 0"
        );
        for tau in 1..ds.episode_len(e) {
            // the action a_{τ-1} taken at o_{τ-1} is stored action row τ
            windows.push(ds.action_row(start + tau), &obs(tau));
            assert_eq!(
                windows.input(),
                train[(tau - 1) * pd..tau * pd],
                "{padding:?} τ = {tau}"
            );
            // and the same newest time index (the transformer's positions)
            assert_eq!(
                (windows.t, train_t[tau - 1]),
                (tau, tau),
                "{padding:?} τ = {tau}"
            );
        }
    }
}

/// An FB-stack update runs and learns something: the FB loss falls on a fixed batch of real windows.
#[test]
fn fb_stack_updates_reduce_the_loss_on_a_fixed_batch() {
    let _serial = common::serial();
    let ds = dataset();
    let views = Views::truth();
    let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
    let n = 32;
    let cfg = FbConfig {
        archi: Archi {
            z_dim: 8,
            preprocessor_dim: 32,
            forward_hidden: 32,
            backward_hidden: 32,
            actor_hidden: 32,
        },
        batch_size: n,
        lr: 1e-3,
        ..FbConfig::default()
    };
    let stack = StackConfig::default();
    let mut agent = FbAgent::<Autodiff<NdArray>>::with_inputs(
        cfg,
        Inputs::Stack(stack),
        od,
        ad,
        od,
        0,
        &Default::default(),
    );
    let mut rng = StdRng::seed_from_u64(1);
    let mut w = WindowBatch::default();
    gather_windows(
        &ds,
        &views,
        stack.window(),
        &plan_windows(&ds, n, &mut rng),
        &mut w,
    );
    let x = StepInputs::windows(&w, Inputs::Stack(stack), od, ad, od);
    assert_eq!(x.sa.len(), n * 4 * (od + ad));
    let noise = cfg.draw_noise(n, 8, ad, &mut rng);
    let first = agent.step(&x, &noise);
    let mut last = first;
    for _ in 0..60 {
        last = agent.step(&x, &noise);
    }
    assert!(last.fb_loss.is_finite() && last.actor_loss.is_finite());
    assert!(
        last.fb_loss < first.fb_loss,
        "FB loss {} after 60 steps vs {} at the first",
        last.fb_loss,
        first.fb_loss
    );
}
