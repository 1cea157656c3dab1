//! The S4d memory (algorithms §5.9) against a direct computation written here: the layer's convolution mode
//! (training) and its step mode (evaluation) against the explicit complex recurrence, in float64, on a
//! 64-step sequence; the encoder's carried state against re-encoding every prefix; gradients into every
//! parameter (Δ, A, C, D and the linears); the fused engine's S4d encoder against Burn's autodiff (output,
//! every parameter gradient, the input gradients for each `Keep`); FB-M with S4d memory trained and
//! evaluated end to end on ndarray and on the fused engine.

use burn::backend::{Autodiff, NdArray};
use burn::module::Param;
use burn::prelude::*;
use fbm::nn::memory::{S4d, S4dEncoder};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::common;
use common::{memory_end_to_end, t, vals};

type I = NdArray;
type B = Autodiff<NdArray>;

/// A complex number, for the recurrence written out here.
#[derive(Clone, Copy, Debug)]
struct C(f64, f64);
impl C {
    fn mul(self, o: C) -> C {
        C(self.0 * o.0 - self.1 * o.1, self.0 * o.1 + self.1 * o.0)
    }
    fn add(self, o: C) -> C {
        C(self.0 + o.0, self.1 + o.1)
    }
    fn div(self, o: C) -> C {
        let n = o.0 * o.0 + o.1 * o.1;
        C(
            (self.0 * o.0 + self.1 * o.1) / n,
            (self.1 * o.0 - self.0 * o.1) / n,
        )
    }
    fn exp(self) -> C {
        let m = self.0.exp();
        C(m * self.1.cos(), m * self.1.sin())
    }
}

/// The layer's outputs at every step of `u` (`[n][l][h]`), by the recurrence s ← Ā s + B̄ u, y = 2·Re(C s) + D u.
fn recurrence(layer: &S4d<I>, u: &[Vec<Vec<f64>>]) -> Vec<Vec<Vec<f64>>> {
    let f = |p: &Param<Tensor<I, 2>>| -> Vec<f64> {
        vals(p.val()).into_iter().map(f64::from).collect()
    };
    let (h, m) = (layer.channels(), layer.modes());
    let log_dt: Vec<f64> = vals(layer.log_dt.val())
        .into_iter()
        .map(f64::from)
        .collect();
    let d: Vec<f64> = vals(layer.d.val()).into_iter().map(f64::from).collect();
    let (lar, aim, cre, cim) = (
        f(&layer.log_a_real),
        f(&layer.a_imag),
        f(&layer.c_real),
        f(&layer.c_imag),
    );
    u.iter()
        .map(|seq| {
            let mut s = vec![C(0.0, 0.0); h * m];
            seq.iter()
                .map(|u_t| {
                    (0..h)
                        .map(|c| {
                            let dt = log_dt[c].exp();
                            let mut y = d[c] * u_t[c];
                            for k in 0..m {
                                let a = C(-lar[c * m + k].exp(), aim[c * m + k]);
                                let abar = C(a.0 * dt, a.1 * dt).exp();
                                let bbar = C(abar.0 - 1.0, abar.1).div(a);
                                let i = c * m + k;
                                s[i] = abar.mul(s[i]).add(C(bbar.0 * u_t[c], bbar.1 * u_t[c]));
                                y += 2.0 * C(cre[i], cim[i]).mul(s[i]).0;
                            }
                            y
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

#[test]
fn s4d_convolution_and_step_modes_equal_the_explicit_recurrence() {
    let _serial = common::serial();
    let (n, l, h, m) = (2, 64, 3, 16);
    let dev = Default::default();
    I::seed(&dev, 5);
    let layer = S4d::<I>::new(h, m, &dev);
    // the diag-lin initialisation
    let aim = vals(layer.a_imag.val());
    assert!((aim[5] - 5.0 * std::f32::consts::PI).abs() < 1e-5);
    assert!(
        vals(layer.log_a_real.val())
            .iter()
            .all(|&x| (x - 0.5f32.ln()).abs() < 1e-6)
    );
    assert!(
        vals(layer.log_dt.val())
            .iter()
            .all(|&x| (1e-3f32.ln()..=1e-1f32.ln()).contains(&x))
    );
    let mut rng = StdRng::seed_from_u64(3);
    let u: Vec<Vec<Vec<f64>>> = (0..n)
        .map(|_| {
            (0..l)
                .map(|_| (0..h).map(|_| rng.random_range(-1.0..1.0)).collect())
                .collect()
        })
        .collect();
    let want = recurrence(&layer, &u);
    let flat = |len: usize| -> Vec<f32> {
        u.iter()
            .flat_map(|seq| seq[..len].iter().flatten().map(|&x| x as f32))
            .collect()
    };
    let mut worst_conv = 0.0f64;
    let mut worst_step = 0.0f64;
    let mut state = Tensor::<I, 2>::zeros([n, 2 * h * m], &dev);
    for step in 0..l {
        // convolution mode over the prefix of step + 1 steps: its last position
        let conv = vals(layer.forward_last(t(&flat(step + 1), [n, step + 1, h])));
        let u_t: Vec<f32> = (0..n)
            .flat_map(|i| u[i][step].iter().map(|&x| x as f32))
            .collect();
        let (next, y) = layer.step(t(&u_t, [n, h]), state);
        state = next;
        let y = vals(y);
        for i in 0..n {
            for c in 0..h {
                let w = want[i][step][c];
                worst_conv = worst_conv.max((f64::from(conv[i * h + c]) - w).abs());
                worst_step = worst_step.max((f64::from(y[i * h + c]) - w).abs());
            }
        }
    }
    eprintln!(
        "S4d over 64 steps: convolution mode {worst_conv:.2e}, step mode {worst_step:.2e} from the recurrence"
    );
    assert!(worst_conv < 1e-5, "convolution mode off by {worst_conv}");
    assert!(worst_step < 1e-5, "step mode off by {worst_step}");
}

#[test]
fn s4d_encoder_carried_state_equals_reencoding_the_prefix() {
    let _serial = common::serial();
    let (n, step_dim, p, m, out, l) = (3, 5, 8, 4, 6, 20);
    let dev = Default::default();
    I::seed(&dev, 1);
    let enc = S4dEncoder::<I>::new(step_dim, p, m, out, true, &dev);
    let mut rng = StdRng::seed_from_u64(2);
    let x: Vec<f32> = (0..n * l * step_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut state = Tensor::<I, 2>::zeros([n, enc.state_dim()], &dev);
    let mut worst = 0.0f32;
    for step in 0..l {
        let x_t: Vec<f32> = (0..n)
            .flat_map(|i| x[(i * l + step) * step_dim..(i * l + step + 1) * step_dim].to_vec())
            .collect();
        let (next, y) = enc.step(t(&x_t, [n, step_dim]), state);
        state = next;
        let prefix: Vec<f32> = (0..n)
            .flat_map(|i| x[i * l * step_dim..(i * l + step + 1) * step_dim].to_vec())
            .collect();
        let whole = vals(enc.forward(t(&prefix, [n, (step + 1) * step_dim])));
        for (a, b) in vals(y).iter().zip(&whole) {
            worst = worst.max((a - b).abs());
        }
    }
    eprintln!("S4d encoder: carried state {worst:.2e} from re-encoding the prefix");
    assert!(worst < 1e-5, "carried state off by {worst}");
}

#[test]
fn s4d_gradients_reach_every_parameter() {
    let _serial = common::serial();
    let (n, step_dim, p, m, out, l) = (4, 3, 6, 4, 5, 10);
    let dev = Default::default();
    B::seed(&dev, 4);
    let enc = S4dEncoder::<B>::new(step_dim, p, m, out, false, &dev);
    let mut rng = StdRng::seed_from_u64(8);
    let x: Vec<f32> = (0..n * l * step_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let y = enc.forward(t(&x, [n, l * step_dim]));
    let target: Vec<f32> = (0..n * out).map(|_| rng.random_range(-1.0..1.0)).collect();
    let loss = (y - t::<B, 2>(&target, [n, out])).powi_scalar(2).sum();
    let grads = loss.backward();
    let norm = |g: Option<Tensor<I, 1>>, what: &str| {
        let g = vals(g.unwrap_or_else(|| panic!("no gradient for {what}")));
        assert!(g.iter().all(|x| x.is_finite()), "{what}");
        let s: f32 = g.iter().map(|x| x * x).sum();
        assert!(s > 0.0, "zero gradient for {what}");
    };
    let s4 = &enc.s4;
    norm(s4.log_dt.val().grad(&grads), "log Δ");
    norm(s4.d.val().grad(&grads), "D");
    for (p, what) in [
        (&s4.log_a_real, "Re A"),
        (&s4.a_imag, "Im A"),
        (&s4.c_real, "Re C"),
        (&s4.c_imag, "Im C"),
        (&enc.mix.weight, "the GLU's linear"),
        (&enc.post.weight, "the post-layer"),
    ] {
        norm(p.val().grad(&grads).map(|g| g.flatten(0, 1)), what);
    }
}

#[test]
fn fbm_with_s4d_memory_trains_and_evaluates_on_ndarray_and_fused() {
    let _serial = common::serial();
    let set = [
        "run.method=fbm",
        "agent.memory.model=\"s4d\"",
        "agent.memory.l=4",
        "agent.memory.l_b=3",
        "agent.memory.s4d_modes=4",
    ];
    let (dir, _) = memory_end_to_end("s4d-train", &set, None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The fused S4d encoder (preprocessor, the S4 layer at the last position, exact GELU, GLU, post-layer and
/// ReLU) equals Burn's forward pass, and its hand-written backward pass — the kernel's chain rule through
/// the zero-order hold included — equals Burn's autodiff: every parameter gradient (log Δ, Re A, Im A, C, D
/// and the linears), the input gradient, and the newest step's input gradient for each `Keep`.
#[test]
fn fused_s4d_encoder_equals_burn_autodiff() {
    let _serial = common::serial();
    use burn::module::AutodiffModule;
    use fbm::nn::fused::burn_io::parameters;
    use fbm::nn::fused::layers::ParamIndex;
    use fbm::nn::fused::memory::s4d as fused;
    use fbm::nn::fused::memory::{InputGrad, Keep};
    let (n, l, step, p, m, out) = (6, 5, 4, 7, 3, 5);
    let dev = Default::default();
    for relu_out in [true, false] {
        B::seed(&dev, 21);
        let enc = S4dEncoder::<B>::new(step, p, m, out, relu_out, &dev);
        let ix = ParamIndex::of(&enc);
        let engine = fused::S4dEncoder::from_burn(&enc, &ix);
        let w = parameters(&enc.valid());
        let mut rng = StdRng::seed_from_u64(12);
        let xv = common::random(n * l * step, &mut rng);
        let dy = common::random(n * out, &mut rng);

        let x = t::<B, 2>(&xv, [n, l * step]).require_grad();
        let y = enc.forward(x.clone());
        let grads = (y.clone() * t::<B, 2>(&dy, [n, out])).sum().backward();
        let burn_g = common::param_grads(&enc, &grads);
        let burn_dx = vals(x.grad(&grads).unwrap());

        let cache = engine.forward_keeping(&w, xv.clone(), n, Keep::All);
        common::assert_close(&cache.out, &vals(y), 1e-5, "output");
        let mut g = vec![0.0; ix.len];
        let dx = engine
            .backward(&w, Some(&mut g), &cache, dy.clone(), n, InputGrad::All)
            .unwrap();
        common::assert_grads_close(&g, &burn_g, &format!("fused S4d (relu_out {relu_out})"));
        // each of the S4 layer's parameters has a gradient (not all zeros)
        for (what, at, len) in [
            ("log Δ", engine.s4.log_dt, p),
            ("Re A", engine.s4.log_a_real, p * m),
            ("Im A", engine.s4.a_imag, p * m),
            ("Re C", engine.s4.c_real, p * m),
            ("Im C", engine.s4.c_imag, p * m),
            ("D", engine.s4.d, p),
        ] {
            assert!(g[at..at + len].iter().any(|&v| v != 0.0), "{what}");
        }
        common::assert_close(&dx, &burn_dx, 1e-4, "input gradient");
        let expect = common::last_cols(&burn_dx, l * step, 2);
        let last = engine
            .backward(&w, None, &cache, dy.clone(), n, InputGrad::LastStep(2))
            .unwrap();
        common::assert_close(&last, &expect, 1e-4, "newest step's input gradient");
        let newest = engine.forward_keeping(&w, xv.clone(), n, Keep::NewestStep);
        common::assert_close(
            &newest.out,
            &cache.out,
            1e-6,
            "output, keeping the newest step",
        );
        let last_kept = engine
            .backward(&w, None, &newest, dy.clone(), n, InputGrad::LastStep(2))
            .unwrap();
        common::assert_close(
            &last_kept,
            &expect,
            1e-4,
            "newest step's input gradient, keeping the newest step",
        );
        let nothing = engine.forward_keeping(&w, xv.clone(), n, Keep::Nothing);
        common::assert_close(&nothing.out, &cache.out, 1e-6, "output, keeping nothing");
    }
}
