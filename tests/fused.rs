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

/// gemm's 256-bit matrix-vector product (`gemv::mixed_gemv_rowmajor` on `V3`, AVX2 + FMA):
/// `dst[r] = a[r, ..] · x` for the rows of a row-major `[m, k]`, plus `dst[r]` when `add`.
fn gemm_v3_gemv(a: &[f32], x: &[f32], m: usize, k: usize, dst: &mut [f32], add: bool) {
    let simd = gemm_common::simd::V3::try_new().expect("the test needs AVX2 and FMA");
    // SAFETY: `a` holds m rows of k, `x` k values, `dst` m values
    unsafe {
        gemm_common::gemv::mixed_gemv_rowmajor::<f32, f32, f32, f32, _>(
            simd,
            m,
            1,
            k,
            dst.as_mut_ptr(),
            1,
            1,
            a.as_ptr(),
            1,
            k as isize,
            x.as_ptr(),
            1,
            1,
            if add { 1.0 } else { 0.0 },
            1.0,
        );
    }
}

/// gemm's 256-bit horizontal kernel (gemm-f32's `microkernel::fma::f32::hx1x1`, one output): `x · y`, plus
/// `dst` when `add`; k ≤ 1,024 (gemm's block).
fn gemm_v3_hdot(x: &[f32], y: &[f32], dst: f32, add: bool) -> f32 {
    assert!(x.len() <= 1024);
    let mut d = dst;
    // SAFETY: x and y hold k values each; the CPU has FMA (checked by the caller)
    unsafe {
        gemm_f32::microkernel::fma::f32::hx1x1(
            x.len(),
            &mut d,
            x.as_ptr(),
            y.as_ptr(),
            1,
            1,
            x.len() as isize,
            x.len() as isize,
            if add { 1.0 } else { 0.0 },
            1.0,
            u8::from(add),
            false,
            false,
            false,
        );
    }
    d
}

/// The fused engine's products that gemm sums as dot products give the same bits on every x86 CPU. gemm
/// sums those in sixteen lanes on a CPU with AVX-512 and in eight without, which round differently (RND
/// collections differed by machine); fbm computes them itself in the 256-bit order. Checked bit for bit
/// against gemm's own 256-bit code (its row-major matrix-vector product and its horizontal kernel) for every
/// length class (below 8, whole groups of 64, remainders, more than one block of 1,024) and for each shape
/// that reaches them: `[m, k] · [k, 1]` (either layout of the vector) with m up to 256 (horizontal) and above
/// (matrix-vector), `[m, k] · [n, k]ᵀ` with m·n ≤ 256, `[1, k] · [n, k]ᵀ` with n > 256, overwrite and
/// accumulate. On a CPU with AVX-512 these fail with gemm's own dispatch.
#[test]
fn dot_products_round_as_gemms_256_bit_code_on_every_cpu() {
    use fbm::nn::fused::kernels::{Product, dot_v3, hdot_v3, matmul};
    if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"))
    {
        eprintln!("no AVX2 + FMA here: nothing to compare against");
        return;
    }
    let mut rng = StdRng::seed_from_u64(41);
    let mut draw = |n: usize| -> Vec<f32> {
        // magnitudes over six decades, so that the order of the sums shows in the last bits
        (0..n)
            .map(|_| {
                let e: f32 = rand::Rng::random_range(&mut rng, -3.0..3.0);
                let s: f32 = rand::Rng::random_range(&mut rng, -1.0..1.0);
                s * 10f32.powf(e)
            })
            .collect()
    };
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let hdots = |a: &[f32], x: &[f32], m: usize, k: usize, c0: &[f32], add: bool| -> Vec<f32> {
        // gemm's blocks of 1,024: the first block overwrites (or adds), the next ones add
        (0..m)
            .map(|r| {
                let row = &a[r * k..(r + 1) * k];
                let mut d = c0[r];
                for (i, (xb, yb)) in row.chunks(1024).zip(x.chunks(1024)).enumerate() {
                    d = gemm_v3_hdot(xb, yb, d, add || i > 0);
                }
                d
            })
            .collect()
    };
    let mut differs = 0; // where the 256-bit order is not the plain left-to-right sum: the test can tell
    for k in [
        1, 2, 3, 5, 8, 9, 17, 63, 64, 65, 71, 127, 128, 129, 200, 256, 300, 513, 1024, 1500,
    ] {
        for m in [1, 3, 64, 256, 257, 300] {
            let (a, x, c0) = (draw(m * k), draw(k), draw(m));
            let plain: Vec<f32> = (0..m)
                .map(|r| (0..k).fold(0f32, |s, i| a[r * k + i].mul_add(x[i], s)))
                .collect();
            for add in [false, true] {
                let want = if m <= 256 {
                    hdots(&a, &x, m, k, &c0, add)
                } else if k > 2 {
                    let mut w = c0.clone();
                    gemm_v3_gemv(&a, &x, m, k, &mut w, add);
                    w
                } else {
                    continue; // gemm's k ≤ 2 kernel: fused multiply-adds in order on every CPU
                };
                if !add && bits(&want) != bits(&plain) {
                    differs += 1;
                }
                if m <= 256 {
                    let h: Vec<f32> = (0..m)
                        .map(|r| hdot_v3(&a[r * k..(r + 1) * k], &x, add.then_some(c0[r])))
                        .collect();
                    assert_eq!(bits(&h), bits(&want), "hdot_v3, m {m}, k {k}, add {add}");
                } else if !add {
                    let d: Vec<f32> = (0..m).map(|r| dot_v3(&a[r * k..(r + 1) * k], &x)).collect();
                    assert_eq!(bits(&d), bits(&want), "dot_v3, m {m}, k {k}");
                }
                for p in [Product::new(m, k, 1), Product::new(m, k, 1).b_t()] {
                    let p = if add { p.add() } else { p };
                    let mut c = c0.clone();
                    matmul(&mut c, &a, &x, p);
                    assert_eq!(bits(&c), bits(&want), "{p:?}");
                }
                // one row times b stored transposed: the same dots, one per row of b (horizontal while
                // the output has at most 256 entries, then the matrix-vector product)
                if m > 1 {
                    let p = Product::new(1, k, m).b_t();
                    let p = if add { p.add() } else { p };
                    let mut c = c0.clone();
                    matmul(&mut c, &x, &a, p);
                    assert_eq!(bits(&c), bits(&want), "{p:?}");
                }
            }
        }
    }
    // a small matrix times one stored transposed (m·n ≤ 256): every entry a horizontal dot
    for (m, n, k) in [(2, 3, 37), (8, 32, 100), (16, 16, 300), (4, 5, 1100)] {
        let (a, b, c0) = (draw(m * k), draw(n * k), draw(m * n));
        for add in [false, true] {
            let want: Vec<f32> = (0..m * n)
                .map(|e| {
                    let (i, j) = (e / n, e % n);
                    hdots(
                        &a[i * k..(i + 1) * k],
                        &b[j * k..(j + 1) * k],
                        1,
                        k,
                        &c0[e..e + 1],
                        add,
                    )[0]
                })
                .collect();
            let p = Product::new(m, k, n).b_t();
            let mut c = c0.clone();
            matmul(&mut c, &a, &b, if add { p.add() } else { p });
            assert_eq!(bits(&c), bits(&want), "[{m}, {k}] · [{n}, {k}]ᵀ, add {add}");
        }
    }
    assert!(
        differs > 20,
        "the 256-bit order differs from a plain sum in {differs} cases only"
    );
}
