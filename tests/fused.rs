//! The hand-written CPU step (`agents::fb::fused`) against Burn's autodiff step (`FbAgent`, itself checked
//! against direct loss computations in tests/fb.rs): the same metrics and the same weights, targets and Adam
//! states after several steps, for FB, FB-stack and FB-M (every memory location; the GRU, S4d and transformer memories), and a lossless round trip through an `FbAgent`.

use burn::backend::{Autodiff, NdArray};
use burn::module::AutodiffModule;
use fbm::agents::core::nets::{Archi, Inputs, MemoryConfig, MemoryModel, MemoryOn, StackConfig};
use fbm::agents::core::step::{FlatBatch, StepInputs};
use fbm::agents::fb::fused::FusedFb;
use fbm::agents::fb::{FbAgent, FbConfig, FbMetrics};
use fbm::nn::fused::burn_io::parameters;
use fbm::nn::fused::layers::ParamIndex;
use fbm::nn::memory::{Power, TransformerConfig};
use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::common;

type B = Autodiff<NdArray>;

fn cfg(n: usize) -> FbConfig {
    FbConfig {
        archi: Archi {
            z_dim: 6,
            preprocessor_dim: 24,
            forward_hidden: 40,
            backward_hidden: 24,
            actor_hidden: 40,
        },
        batch_size: n,
        lr: 1e-3,
        adam_epsilon: ADAM_EPSILON,
        ..FbConfig::default()
    }
}

/// Which network and parameter tensor the flat index `i` of [`all_params`] falls in.
fn locate(a: &FbAgent<B>, mut i: usize) -> String {
    let m = a.model.valid();
    let parts = [
        ("F", ParamIndex::of(&m.nets.f)),
        ("B", ParamIndex::of(&m.nets.b)),
        ("actor", ParamIndex::of(&m.actor)),
        ("F target", ParamIndex::of(&a.f_target)),
        ("B target", ParamIndex::of(&a.b_target)),
    ];
    for (name, ix) in parts {
        if i < ix.len {
            let (k, (_, at, shape)) = ix
                .params
                .iter()
                .enumerate()
                .rfind(|(_, p)| p.1 <= i)
                .unwrap();
            return format!("{name} tensor {k} {shape:?}, element {}", i - at);
        }
        i -= ix.len;
    }
    unreachable!()
}

fn all_params(a: &FbAgent<B>) -> Vec<f32> {
    let mut v = parameters(&a.model.valid());
    v.extend(parameters(&a.f_target));
    v.extend(parameters(&a.b_target));
    v
}

/// Inputs of width `inputs` from a random batch (for FB-stack: random windows of the right widths).
fn batch(inputs: Inputs, n: usize, od: usize, ad: usize, rng: &mut StdRng) -> StepInputs {
    match inputs {
        Inputs::Flat => {
            let mut b = FlatBatch::random(n, od, ad, od, rng);
            b.discount[1] = 0.0;
            StepInputs::flat(&b, od, ad)
        }
        windowed => fbm::bench::random_fb_inputs(windowed, n, od, ad, rng),
    }
}

fn close_metrics(a: &FbMetrics, b: &FbMetrics, ctx: &str) {
    common::close_metric_pairs(
        ctx,
        &[
            ("fb_loss", a.fb_loss, b.fb_loss),
            ("fb_diag", a.fb_diag, b.fb_diag),
            ("fb_offdiag", a.fb_offdiag, b.fb_offdiag),
            ("ortho_loss", a.ortho_loss, b.ortho_loss),
            ("ortho_offdiag", a.ortho_offdiag, b.ortho_offdiag),
            ("actor_loss", a.actor_loss, b.actor_loss),
        ],
    );
}

/// Adam's ε in these checks: Adam divides each gradient by its own running scale, so at the default 1e-8 a
/// gradient at the rounding level moves its parameter by a full lr in whichever direction rounding picks, and
/// no bound below lr could hold (the old rule allowed 2·lr a step and 0.1% of the values free: it passed a
/// flipped sign in six values of B's LayerNorm-bias gradient). With ε = 1e-3 a gradient g moves its parameter
/// by lr·g/(|g| + ε): the engines' gradients differ by up to ~1e-5 (the S4d's and the transformer's
/// exponentials and power steps), which moves a parameter by a hundredth of lr, while a gradient of 1e-2
/// still moves it by 0.9 lr, so an error in a gradient (a flipped sign, a missing term) shows as a difference
/// of order lr. The arithmetic under test is the same at every ε.
const ADAM_EPSILON: f32 = 1e-3;

/// Every parameter (F, B, the actor, both targets) agrees to 5% of lr after one step from the same state:
/// no allowance, no exceptions. Measured worst over seeds 7, 11, 23: 2.5% of lr (the transformer's first
/// step, where Adam's step depends most on g); FB and FB-stack below 0.02%. A flipped sign in B's LayerNorm-bias
/// gradients gives 2.0 lr.
fn close_params(agent: &FbAgent<B>, other: &FbAgent<B>, lr: f32, ctx: &str) {
    let (a, b) = (&all_params(agent), &all_params(other));
    let (worst_at, worst) = common::worst_difference(a, b);
    eprintln!(
        "{ctx}: {} parameters, worst difference {worst:e} = {:.4} lr ({})",
        a.len(),
        worst / lr,
        locate(agent, worst_at)
    );
    assert!(
        worst <= 0.05 * lr,
        "{ctx}: {} differs by {worst:e} = {:.3} lr (bound 0.05 lr)",
        locate(agent, worst_at),
        worst / lr
    );
}

fn check(inputs: Inputs) {
    // one agent-building test at a time (`common::serial`): interleaved, their draws mixed
    let _serial = common::serial();
    let (n, od, ad) = (24, 9, 4);
    let cfg = cfg(n);
    let lr = cfg.lr as f32;
    let dev = Default::default();
    let ctx = format!("{inputs:?}");
    let mut rng = StdRng::seed_from_u64(7);

    // three steps run apart on the two engines: the metrics agree at every step (rounding compounds into the
    // weights, so they are compared step by step below)
    let mut burn = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 5, &dev);
    let mut fused = FusedFb::from_agent(&burn);
    for s in 0..3 {
        let x = batch(inputs, n, od, ad, &mut rng);
        let noise = cfg.draw_noise(n, cfg.archi.z_dim, ad, &mut rng);
        close_metrics(
            &burn.step(&x, &noise),
            &fused.step(&x, &noise),
            &format!("{ctx} apart, step {s}"),
        );
    }

    // step by step from Burn's state (weights, targets, Adam moments and t): metrics, then every parameter
    let mut burn = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 5, &dev);
    let mut out = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 99, &dev);
    for s in 0..4 {
        let mut fused = FusedFb::from_agent(&burn);
        let x = batch(inputs, n, od, ad, &mut rng);
        let noise = cfg.draw_noise(n, cfg.archi.z_dim, ad, &mut rng);
        close_metrics(
            &burn.step(&x, &noise),
            &fused.step(&x, &noise),
            &format!("{ctx} step {s}"),
        );
        fused.export_into(&mut out);
        close_params(&burn, &out, lr, &format!("{ctx} after step {s}"));
    }

    // the exported Adam moments: one more Burn step of the exported agent and of Burn's own
    let x = batch(inputs, n, od, ad, &mut rng);
    let noise = cfg.draw_noise(n, cfg.archi.z_dim, ad, &mut rng);
    close_metrics(
        &burn.step(&x, &noise),
        &out.step(&x, &noise),
        &format!("{ctx} exported Adam step"),
    );
    close_params(&burn, &out, lr, &format!("{ctx} exported Adam"));

    // a round trip through an FbAgent loses nothing
    let mut again = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 123, &dev);
    FusedFb::from_agent(&out).export_into(&mut again);
    assert_eq!(all_params(&out), all_params(&again));
}

#[test]
fn fused_step_equals_burn_fb() {
    check(Inputs::Flat);
}

#[test]
fn fused_step_equals_burn_fb_stack() {
    check(Inputs::Stack(StackConfig {
        l: 3,
        l_b: 2,
        b_relu: true,
        ..StackConfig::default()
    }));
}

fn memory(on: MemoryOn) -> Inputs {
    Inputs::Memory(MemoryConfig {
        on,
        l: 4,
        l_b: 3,
        gru_dim: 16,
        ..MemoryConfig::default()
    })
}

#[test]
fn fused_step_equals_burn_fbm() {
    check(memory(MemoryOn::All));
}

#[test]
fn fused_step_equals_burn_fbm_s4d() {
    check(Inputs::Memory(MemoryConfig {
        model: MemoryModel::S4d,
        s4d_modes: 4,
        ..match memory(MemoryOn::All) {
            Inputs::Memory(m) => m,
            _ => unreachable!(),
        }
    }));
}

/// The transformer memory with dropout off (Burn's masks come from its own generator; the fused engine
/// draws its own): the σ-linears' power iteration, positions and attention step by step, with the
/// reference's schedule (a power step before every forward pass, the targets' u and v their own) and with
/// fbm's earlier one (once per update, u and v Polyak-averaged).
#[test]
fn fused_step_equals_burn_fbm_transformer() {
    for power in [Power::EveryForward, Power::PerUpdate] {
        check(Inputs::Memory(MemoryConfig {
            model: MemoryModel::Transformer,
            transformer: TransformerConfig {
                dim: 8,
                heads: 2,
                ff: 12,
                dropout: 0.0,
                power,
                ..TransformerConfig::default()
            },
            ..match memory(MemoryOn::All) {
                Inputs::Memory(m) => m,
                _ => unreachable!(),
            }
        }));
    }
}

#[test]
fn fused_step_equals_burn_fbm_memory_locations() {
    check(memory(MemoryOn::FPi));
    check(Inputs::Memory(MemoryConfig {
        b_relu: true,
        ..match memory(MemoryOn::B) {
            Inputs::Memory(m) => m,
            _ => unreachable!(),
        }
    }));
}

/// The rational tanh against f64 tanh on a dense grid: absolute error below 1e-6 everywhere (measured 4.4e-7,
/// about 7 f32 ulps near ±1), odd, saturating.
#[test]
fn fast_tanh_is_accurate() {
    let _serial = common::serial();
    let mut worst = 0.0f64;
    for i in -2_000_000..=2_000_000 {
        let x = i as f32 * 1e-5;
        let e = (fbm::nn::fused::kernels::fast_tanh(x) as f64 - (x as f64).tanh()).abs();
        worst = worst.max(e);
    }
    for x in [9.0f32, 20.0, 1e6, f32::MAX] {
        assert!((fbm::nn::fused::kernels::fast_tanh(x) - 1.0).abs() < 1e-6);
        assert_eq!(
            fbm::nn::fused::kernels::fast_tanh(-x),
            -fbm::nn::fused::kernels::fast_tanh(x)
        );
    }
    eprintln!("fast_tanh: worst absolute error {worst:e} on [-20, 20]");
    assert!(worst < 1e-6, "fast_tanh error {worst}");
}

/// `two_mut` hands out exactly the two named ranges, whichever comes first in the buffer, and refuses
/// overlapping ones; `Local` rebases a sub-network to its own slice.
#[test]
fn two_mut_and_local_views_name_the_right_slices() {
    let _serial = common::serial();
    use fbm::nn::fused::layers::{Linear, Local, two_mut, two_mut_at};
    let mut g: Vec<f32> = (0..20).map(|v| v as f32).collect();
    for (a, b) in [(2..5, 9..12), (9..12, 2..5)] {
        let (x, y) = two_mut(&mut g, &a, &b);
        assert_eq!(x.to_vec(), a.clone().map(|v| v as f32).collect::<Vec<_>>());
        assert_eq!(y.to_vec(), b.clone().map(|v| v as f32).collect::<Vec<_>>());
        x[0] = -1.0;
        y[0] = -2.0;
        assert_eq!((g[a.start], g[b.start]), (-1.0, -2.0));
        g[a.start] = a.start as f32;
        g[b.start] = b.start as f32;
    }
    let (x, y) = two_mut_at(&mut g[4..], 4, &(6..8), &(14..16));
    assert_eq!((x.to_vec(), y.to_vec()), (vec![6.0, 7.0], vec![14.0, 15.0]));
    let overlap = std::panic::catch_unwind(move || {
        let mut g = vec![0.0f32; 10];
        let _ = two_mut(&mut g, &(2..6), &(5..8));
    });
    assert!(overlap.is_err(), "overlapping ranges must be refused");

    // a Linear at offsets w = 7 (2 × 3) and b = 13 (3) rebased to its slice 7..16
    let lin = Linear {
        w: 7,
        b: 13,
        i: 2,
        o: 3,
    };
    let local = Local::of(&lin);
    assert_eq!(local.range, 7..16);
    assert_eq!((local.net.w, local.net.b), (0, 6));
    let buf: Vec<f32> = (0..20).map(|v| v as f32 * 0.1).collect();
    let x = [1.0f32, -2.0];
    assert_eq!(
        local.net.forward(local.of_buf(&buf), &x, 1),
        lin.forward(&buf, &x, 1)
    );
}

/// The fused engine's matrix product against the product written out, for every operand layout and both
/// writes: `c (+)= op(a) · op(b)` with `op(a) [m, k]`, `op(b) [k, n]`, transposed operands stored transposed.
#[test]
fn matmul_equals_the_product_written_out_for_every_layout() {
    use fbm::nn::fused::kernels::{Product, matmul, matmul_serial};
    let (m, k, n) = (5, 7, 3);
    let mut rng = StdRng::seed_from_u64(4);
    let a = common::random(m * k, &mut rng); // op(a) row-major [m, k]
    let b = common::random(k * n, &mut rng); // op(b) row-major [k, n]
    let transpose = |x: &[f32], r: usize, c: usize| -> Vec<f32> {
        (0..c * r).map(|i| x[(i % r) * c + i / r]).collect()
    };
    let c0 = common::random(m * n, &mut rng);
    let mut want = vec![0.0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            want[i * n + j] = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
        }
    }
    for (ta, tb, add) in (0..8).map(|x| (x & 1 == 1, x & 2 == 2, x & 4 == 4)) {
        let mut p = Product::new(m, k, n);
        let sa = if ta {
            p = p.a_t();
            transpose(&a, m, k)
        } else {
            a.clone()
        };
        let sb = if tb {
            p = p.b_t();
            transpose(&b, k, n)
        } else {
            b.clone()
        };
        if add {
            p = p.add();
        }
        for serial in [false, true] {
            let mut c = c0.clone();
            if serial {
                matmul_serial(&mut c, &sa, &sb, p);
            } else {
                matmul(&mut c, &sa, &sb, p);
            }
            let expect: Vec<f32> = (0..m * n)
                .map(|i| want[i] + if add { c0[i] } else { 0.0 })
                .collect();
            common::assert_close(&c, &expect, 1e-5, &format!("{p:?} serial {serial}"));
        }
    }
}
