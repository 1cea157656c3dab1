//! The transformer memory (algorithms §5.8) against a direct computation written here in float64: the
//! preprocessor, the embedding plus sinusoidal positions, the σ-reparameterised qkv / output / feed-forward
//! linears, 2-head causal attention with per-head scales, the NormFormer LayerNorms, the final LayerNorm and
//! the post-layer, at every position of a small window with random parameters; the last-position pooling and
//! the causal mask; the power iteration (one step by its formula, many steps to the largest singular value);
//! gradients into every parameter (γ of each σ-reparameterised linear included) and none into u, v; FB-M
//! with the transformer trained and evaluated on ndarray and on the fused engine, refused with one sentence
//! for sizes that build no layer; the fused encoder against Burn's autodiff (exact resume: `tests/train.rs`; the evaluation's sliding window at the env
//! step's positions: `tests/fbm.rs`).

use burn::backend::{Autodiff, NdArray};
use burn::module::{Module, ModuleMapper, Param};
use burn::nn::{LayerNorm, Linear};
use burn::prelude::*;
use burn::tensor::TensorData;
use fbm::nn::memory::transformer::{SigmaLinear, sinusoidal, window_positions};
use fbm::nn::memory::{Positions, TransformerConfig, TransformerEncoder, Windows};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::common;
use common::{fbm, memory_end_to_end, t, vals};

type I = NdArray;
type B = Autodiff<NdArray>;

fn f64s<Bk: Backend, const D: usize>(x: Tensor<Bk, D>) -> Vec<f64> {
    vals(x).into_iter().map(f64::from).collect()
}

/// Every float parameter replaced by U(-1, 1) draws (LayerNorm scales and biases, γ, head scales, u and v
/// included), so that no parameter can hide behind its initial value of 0 or 1.
struct Randomize(StdRng);
impl<Bk: Backend> ModuleMapper<Bk> for Randomize {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<Bk, D>>) -> Param<Tensor<Bk, D>> {
        let (id, value, mapper) = param.consume();
        let shape = value.shape();
        let v: Vec<f32> = (0..shape.num_elements())
            .map(|_| self.0.random_range(-1.0f32..1.0))
            .collect();
        let fresh = Tensor::from_data(TensorData::new(v, shape), &value.device());
        Param::from_mapped_value(id, fresh.set_require_grad(value.is_require_grad()), mapper)
    }
}

// ------------------------------------------------------------------------------ the direct computation

/// A linear's `[in, out]` weight and bias, in float64.
struct Lin {
    w: Vec<f64>,
    b: Vec<f64>,
    i: usize,
    o: usize,
}

impl Lin {
    fn of(l: &Linear<I>) -> Lin {
        let [i, o] = l.weight.dims();
        Lin {
            w: f64s(l.weight.val()),
            b: l.bias.as_ref().map_or(vec![0.0; o], |b| f64s(b.val())),
            i,
            o,
        }
    }

    /// `γ / σ̂ · W` with σ̂ = unit(v)ᵀ W unit(u) computed here.
    fn sigma(s: &SigmaLinear<I>) -> Lin {
        let [i, o] = s.weight.dims();
        let w = f64s(s.weight.val());
        let unit = |x: Vec<f64>| {
            let n = x.iter().map(|a| a * a).sum::<f64>().sqrt();
            x.into_iter().map(|a| a / n).collect::<Vec<_>>()
        };
        let (u, v) = (unit(f64s(s.u.val())), unit(f64s(s.v.val())));
        let mut sigma = 0.0;
        for a in 0..i {
            for b in 0..o {
                sigma += v[a] * w[a * o + b] * u[b];
            }
        }
        let gamma = f64s(s.gamma.val())[0];
        Lin {
            w: w.iter().map(|x| x * gamma / sigma).collect(),
            b: s.bias.as_ref().map_or(vec![0.0; o], |b| f64s(b.val())),
            i,
            o,
        }
    }

    fn apply(&self, x: &[f64]) -> Vec<f64> {
        assert_eq!(x.len(), self.i);
        (0..self.o)
            .map(|b| {
                self.b[b]
                    + (0..self.i)
                        .map(|a| x[a] * self.w[a * self.o + b])
                        .sum::<f64>()
            })
            .collect()
    }
}

fn layer_norm(ln: &LayerNorm<I>, x: &[f64]) -> Vec<f64> {
    let g = f64s(ln.gamma.val());
    let b = ln.beta.as_ref().map(|b| f64s(b.val())).unwrap();
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n;
    x.iter()
        .enumerate()
        .map(|(k, a)| (a - mean) / (var + 1e-5).sqrt() * g[k] + b[k])
        .collect()
}

fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// The encoder's output at every position of one window `x [L][in]` whose newest step is at time `t`.
fn direct(
    enc: &TransformerEncoder<I>,
    x: &[Vec<f64>],
    t_last: usize,
    heads: usize,
) -> Vec<Vec<f64>> {
    let (layers, ln, relu_out) = enc.pre.parts();
    assert!(relu_out && layers.len() == 2);
    let (pre0, pre1, pre_ln) = (Lin::of(&layers[0]), Lin::of(&layers[1]), ln.unwrap());
    let embed = Lin::of(&enc.embed);
    let l = x.len();
    let d = embed.o;
    let layer = &enc.layer;
    let (qkv, out) = (Lin::sigma(&layer.qkv), Lin::sigma(&layer.out));
    let (ff1, ff2) = (Lin::sigma(&layer.ff1), Lin::sigma(&layer.ff2));
    let scale = f64s(layer.head_scale.val());
    let post = Lin::of(&enc.post);
    // positions t − (L − 1) + i and their sinusoids, written out
    let xs: Vec<Vec<f64>> = (0..l)
        .map(|i| {
            let h: Vec<f64> = layer_norm(pre_ln, &pre0.apply(&x[i]))
                .into_iter()
                .map(f64::tanh)
                .collect();
            let e: Vec<f64> = pre1.apply(&h).into_iter().map(|a| a.max(0.0)).collect();
            let pos = t_last as f64 - (l - 1) as f64 + i as f64;
            let pe: Vec<f64> = (0..d)
                .map(|c| {
                    let angle = pos / 10000f64.powf((c - c % 2) as f64 / d as f64);
                    if c % 2 == 0 { angle.sin() } else { angle.cos() }
                })
                .collect();
            add(&embed.apply(&e), &pe)
        })
        .collect();
    let h1: Vec<Vec<f64>> = xs
        .iter()
        .map(|x| qkv.apply(&layer_norm(&layer.ln1, x)))
        .collect();
    let dh = d / heads;
    (0..l)
        .map(|i| {
            let mut att = vec![0.0; d];
            for h in 0..heads {
                let q = &h1[i][h * dh..(h + 1) * dh];
                // causal: keys 0..=i
                let scores: Vec<f64> = (0..=i)
                    .map(|j| {
                        let k = &h1[j][d + h * dh..d + (h + 1) * dh];
                        q.iter().zip(k).map(|(a, b)| a * b).sum::<f64>() / (dh as f64).sqrt()
                    })
                    .collect();
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = scores.iter().map(|s| (s - m).exp()).sum();
                for (j, s) in scores.iter().enumerate() {
                    let w = (s - m).exp() / z;
                    for c in 0..dh {
                        att[h * dh + c] += scale[h] * w * h1[j][2 * d + h * dh + c];
                    }
                }
            }
            let x = add(&xs[i], &layer_norm(&layer.ln2, &out.apply(&att)));
            let f: Vec<f64> = ff1
                .apply(&layer_norm(&layer.ln3, &x))
                .into_iter()
                .map(|a| if a > 0.0 { a } else { 0.01 * a })
                .collect();
            let y = add(&x, &ff2.apply(&layer_norm(&layer.ln4, &f)));
            post.apply(&layer_norm(&enc.ln_out, &y))
                .into_iter()
                .map(|a| if enc.relu_out { a.max(0.0) } else { a })
                .collect()
        })
        .collect()
}

fn small_encoder<Bk: Backend>(
    step_dim: usize,
    out: usize,
    dropout: f64,
    seed: u64,
) -> TransformerEncoder<Bk> {
    let dev = Default::default();
    Bk::seed(&dev, seed);
    let cfg = TransformerConfig {
        dim: 8,
        heads: 2,
        ff: 12,
        dropout,
        positions: Positions::Absolute,
        ..TransformerConfig::default()
    };
    TransformerEncoder::new(step_dim, 6, &cfg, out, false, &dev)
}

#[test]
fn transformer_equals_a_direct_computation_at_every_position() {
    let _serial = common::serial();
    let (n, step_dim, out, l) = (3, 4, 5, 7);
    let enc =
        small_encoder::<I>(step_dim, out, 0.0, 1).map(&mut Randomize(StdRng::seed_from_u64(2)));
    let mut rng = StdRng::seed_from_u64(3);
    let x: Vec<f32> = (0..n * l * step_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    // windows ending early in an episode (negative positions of padded steps) and late
    let t_last = [2usize, 40, 999];
    let all = vals(enc.forward_all(t(&x, [n, l * step_dim]), &t_last)); // [n, l, out]
    let last = vals(enc.forward(t(&x, [n, l * step_dim]), &t_last)); // [n, out]
    let mut worst = 0.0f64;
    for r in 0..n {
        let window: Vec<Vec<f64>> = (0..l)
            .map(|i| {
                x[(r * l + i) * step_dim..][..step_dim]
                    .iter()
                    .map(|&a| f64::from(a))
                    .collect()
            })
            .collect();
        let want = direct(&enc, &window, t_last[r], 2);
        for i in 0..l {
            for c in 0..out {
                let got = f64::from(all[(r * l + i) * out + c]);
                worst = worst.max((got - want[i][c]).abs() / want[i][c].abs().max(1.0));
            }
        }
        for c in 0..out {
            let pooled = f64::from(last[r * out + c]);
            worst = worst.max((pooled - want[l - 1][c]).abs() / want[l - 1][c].abs().max(1.0));
        }
    }
    eprintln!("transformer: {worst:.2e} from the float64 computation");
    assert!(worst < 1e-4, "off by {worst}");

    // the causal mask: a change at step k moves no output before k, and moves the last output
    let k = 3;
    let mut x2 = x.clone();
    for v in &mut x2[k * step_dim..(k + 1) * step_dim] {
        *v = -3.0 * v.signum() - *v;
    }
    let all2 = vals(enc.forward_all(t(&x2, [n, l * step_dim]), &t_last));
    let row0 = |a: &[f32], i: usize| a[i * out..(i + 1) * out].to_vec();
    for i in 0..k {
        assert_eq!(row0(&all, i), row0(&all2, i), "position {i} saw step {k}");
    }
    assert_ne!(
        row0(&all, l - 1),
        row0(&all2, l - 1),
        "the last position sees step {k}"
    );
    // positions matter: the same window at another time gives another encoding
    let moved = vals(enc.forward(t(&x, [n, l * step_dim]), &[3, 40, 999]));
    assert_ne!(moved[..out], last[..out]);
    assert_eq!(moved[out..], last[out..]);
}

#[test]
fn sinusoidal_positions_and_window_positions() {
    let _serial = common::serial();
    let pos = [0.0f32, 1.0, -3.0, 500.0];
    let pe = vals(sinusoidal::<I>(&pos, 6, &Default::default()));
    for (r, &p) in pos.iter().enumerate() {
        for c in 0..6 {
            let angle = f64::from(p) / 10000f64.powf((2 * (c / 2)) as f64 / 6.0);
            let want = if c % 2 == 0 { angle.sin() } else { angle.cos() };
            assert!(
                (f64::from(pe[r * 6 + c]) - want).abs() < 1e-5,
                "pe[{p}][{c}]"
            );
        }
    }
    assert_eq!(
        window_positions(&[5, 0], 3, Positions::Absolute),
        vec![3.0, 4.0, 5.0, -2.0, -1.0, 0.0]
    );
    assert_eq!(
        window_positions(&[5, 0, 999], 3, Positions::Window),
        vec![0.0, 1.0, 2.0, 0.0, 1.0, 2.0, 0.0, 1.0, 2.0],
        "order within the window, whatever the time"
    );
}

#[test]
fn power_iteration_step_and_convergence() {
    let _serial = common::serial();
    let dev = Default::default();
    I::seed(&dev, 5);
    let (i, o) = (5, 4);
    let s = SigmaLinear::<I>::new(i, o, true, &dev);
    let w = f64s(s.weight.val()); // [in, out]
    let unit = |x: Vec<f64>| {
        let n = x.iter().map(|a| a * a).sum::<f64>().sqrt();
        x.into_iter().map(|a| a / n).collect::<Vec<_>>()
    };
    let u0 = unit(f64s(s.u.val()));
    // v ← unit(Wᵀ u) = unit(weight · u), u ← unit(W v) = unit(weightᵀ · v)
    let v1 = unit(
        (0..i)
            .map(|a| (0..o).map(|b| w[a * o + b] * u0[b]).sum())
            .collect(),
    );
    let u1 = unit(
        (0..o)
            .map(|b| (0..i).map(|a| w[a * o + b] * v1[a]).sum())
            .collect(),
    );
    let s = s.power_step();
    for (got, want, what) in [(f64s(s.v.val()), &v1, "v"), (f64s(s.u.val()), &u1, "u")] {
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{what}: {g} vs {w}");
        }
    }
    // many steps: σ̂ tends to the largest singular value, found here by power iteration on WᵀW in float64
    let mut s = s;
    for _ in 0..200 {
        s = s.power_step();
    }
    let mut v = vec![1.0; i];
    for _ in 0..2000 {
        let wv: Vec<f64> = (0..o)
            .map(|b| (0..i).map(|a| w[a * o + b] * v[a]).sum())
            .collect();
        v = unit(
            (0..i)
                .map(|a| (0..o).map(|b| w[a * o + b] * wv[b]).sum())
                .collect(),
        );
    }
    let wv: Vec<f64> = (0..o)
        .map(|b| (0..i).map(|a| w[a * o + b] * v[a]).sum())
        .collect();
    let sigma_max = wv.iter().map(|x| x * x).sum::<f64>().sqrt();
    let sigma = f64s(s.sigma())[0];
    eprintln!("σ̂ after 201 power steps {sigma:.6}, largest singular value {sigma_max:.6}");
    assert!((sigma - sigma_max).abs() < 1e-4 * sigma_max);
    // the effective weight has spectral norm γ = 1
    let eff = f64s(s.effective_weight());
    let ew: Vec<f64> = (0..o)
        .map(|b| (0..i).map(|a| eff[a * o + b] * v[a]).sum())
        .collect();
    assert!((ew.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs() < 1e-4);
}

#[test]
fn transformer_gradients_reach_every_parameter_and_not_u_v() {
    let _serial = common::serial();
    let (n, step_dim, out, l) = (4, 3, 5, 6);
    let enc = small_encoder::<B>(step_dim, out, 0.05, 4);
    let mut rng = StdRng::seed_from_u64(8);
    let x: Vec<f32> = (0..n * l * step_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let y = enc.forward(t(&x, [n, l * step_dim]), &[0, 3, 10, 900]);
    let target: Vec<f32> = (0..n * out).map(|_| rng.random_range(-1.0..1.0)).collect();
    let loss = (y - t::<B, 2>(&target, [n, out])).powi_scalar(2).sum();
    let grads = loss.backward();
    let check = |g: Option<Tensor<I, 1>>, what: &str| {
        let g = vals(g.unwrap_or_else(|| panic!("no gradient for {what}")));
        assert!(g.iter().all(|x| x.is_finite()), "{what}");
        assert!(
            g.iter().map(|x| x * x).sum::<f32>() > 0.0,
            "zero gradient for {what}"
        );
    };
    let layer = &enc.layer;
    for (s, name) in [
        (&layer.qkv, "qkv"),
        (&layer.out, "out"),
        (&layer.ff1, "ff1"),
        (&layer.ff2, "ff2"),
    ] {
        check(
            s.weight.val().grad(&grads).map(|g| g.flatten(0, 1)),
            &format!("{name} W"),
        );
        check(s.gamma.val().grad(&grads), &format!("{name} γ"));
        if let Some(b) = &s.bias {
            check(b.val().grad(&grads), &format!("{name} bias"));
        }
        assert!(s.u.val().grad(&grads).is_none(), "{name} u has no gradient");
        assert!(s.v.val().grad(&grads).is_none(), "{name} v has no gradient");
    }
    check(layer.head_scale.val().grad(&grads), "head scales");
    for (ln, name) in [
        (&layer.ln1, "LN1"),
        (&layer.ln2, "LN2"),
        (&layer.ln3, "LN3"),
        (&layer.ln4, "LN4"),
        (&enc.ln_out, "final LN"),
    ] {
        check(ln.gamma.val().grad(&grads), &format!("{name} scale"));
    }
    check(
        enc.embed.weight.val().grad(&grads).map(|g| g.flatten(0, 1)),
        "embedding",
    );
    check(
        enc.post.weight.val().grad(&grads).map(|g| g.flatten(0, 1)),
        "post-layer",
    );
    let (layers, ..) = enc.pre.parts();
    check(
        layers[0].weight.val().grad(&grads).map(|g| g.flatten(0, 1)),
        "preprocessor",
    );
}

#[test]
fn fbm_with_transformer_memory_trains_and_evaluates_on_ndarray_and_fused() {
    let _serial = common::serial();
    let set = [
        "run.method=fbm",
        "agent.memory.model=\"transformer\"",
        "agent.memory.l=4",
        "agent.memory.l_b=3",
        "agent.memory.transformer.dim=8",
        "agent.memory.transformer.heads=2",
        "agent.memory.transformer.ff=16",
    ];
    let (dir, args) = memory_end_to_end("transformer-train", &set, None);
    // sizes that cannot build a layer: one sentence, nothing written
    let bad = dir.join("bad");
    let mut a: Vec<&str> = args.iter().map(String::as_str).collect();
    a.extend(["--backend", "ndarray", "--out", bad.to_str().unwrap()]);
    a.extend(["--set", "agent.memory.transformer.heads=3"]);
    let o = fbm(&a);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("must be a positive multiple of heads") && e.lines().count() == 1,
        "{e}"
    );
    assert!(!bad.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The fused transformer encoder (preprocessor, embedding and positions, the NormFormer layer at the last
/// position with its σ-reparameterised linears, the final LayerNorm, post-layer and ReLU) equals Burn's
/// forward pass with dropout off, and its hand-written backward pass equals Burn's autodiff: every parameter
/// gradient (γ of each σ-linear through σ̂, the heads' scales, the LayerNorms; none into u, v), the input
/// gradient and the newest step's; its power iteration on the buffer equals the Burn model's.
#[test]
fn fused_transformer_encoder_equals_burn_autodiff() {
    let _serial = common::serial();
    use burn::module::AutodiffModule;
    use fbm::nn::fused::burn_io::parameters;
    use fbm::nn::fused::layers::ParamIndex;
    use fbm::nn::fused::memory::InputGrad;
    use fbm::nn::fused::memory::transformer as fused;
    let (n, l, step, p, out) = (5, 4, 3, 6, 4);
    let dev = Default::default();
    let cfg = TransformerConfig {
        dim: 8,
        heads: 2,
        ff: 12,
        dropout: 0.0,
        positions: Positions::Absolute,
        ..TransformerConfig::default()
    };
    for relu_out in [true, false] {
        B::seed(&dev, 31);
        let enc = TransformerEncoder::<B>::new(step, p, &cfg, out, relu_out, &dev).power_step();
        let ix = ParamIndex::of(&enc);
        let engine = fused::TransformerEncoder::from_burn(&enc, &ix);
        let w = parameters(&enc.valid());
        let mut rng = StdRng::seed_from_u64(13);
        let xv = common::random(n * l * step, &mut rng);
        let dy = common::random(n * out, &mut rng);
        // windows at the episode's start (negative positions for the padded steps) and later
        let t_last: Vec<usize> = (0..n).map(|i| [0, 2, 3, 17, 250][i]).collect();

        let x = t::<B, 2>(&xv, [n, l * step]).require_grad();
        let y = enc.forward(x.clone(), &t_last);
        let grads = (y.clone() * t::<B, 2>(&dy, [n, out])).sum().backward();
        let burn_g = common::param_grads(&enc, &grads);
        let burn_dx = vals(x.grad(&grads).unwrap());

        let cache = engine.forward(&w, xv.clone(), &t_last, n, None);
        common::assert_close(&cache.out_rows, &vals(y), 1e-5, "output");
        let mut g = vec![0.0; ix.len];
        let dx = engine
            .backward(&w, Some(&mut g), &cache, dy.clone(), n, InputGrad::All)
            .unwrap();
        common::assert_grads_close(
            &g,
            &burn_g,
            &format!("fused transformer (relu_out {relu_out})"),
        );
        for (what, s) in [
            ("qkv", &engine.qkv),
            ("out", &engine.out),
            ("ff1", &engine.ff1),
            ("ff2", &engine.ff2),
        ] {
            assert!(g[s.gamma] != 0.0, "{what}: no gradient into γ");
            assert!(
                g[s.u..s.u + s.o]
                    .iter()
                    .chain(&g[s.v..s.v + s.i])
                    .all(|&v| v == 0.0),
                "{what}: a gradient into u or v"
            );
        }
        common::assert_close(&dx, &burn_dx, 1e-4, "input gradient");
        let expect = common::last_cols(&burn_dx, l * step, 2);
        let last = engine
            .backward(&w, None, &cache, dy.clone(), n, InputGrad::LastStep(2))
            .unwrap();
        common::assert_close(&last, &expect, 1e-4, "newest step's input gradient");

        // the power iteration on the buffer
        let mut stepped = w.clone();
        engine.power_step(&mut stepped);
        common::assert_close(
            &stepped,
            &parameters(&enc.valid().power_step()),
            1e-5,
            "power step",
        );
    }
}

/// FB-M with a tiny transformer memory (D = 8, 2 heads, d_ff 12, L = L_B = 3) and tiny widths, batch `n`;
/// the rest of the transformer's settings from `tf`.
fn tiny_transformer_fbm(
    tf: TransformerConfig,
    n: usize,
) -> (fbm::agents::core::nets::Inputs, fbm::agents::fb::FbConfig) {
    use fbm::agents::core::nets::{Archi, Inputs, MemoryConfig, MemoryModel};
    let inputs = Inputs::Memory(MemoryConfig {
        model: MemoryModel::Transformer,
        l: 3,
        l_b: 3,
        transformer: TransformerConfig {
            dim: 8,
            heads: 2,
            ff: 12,
            ..tf
        },
        ..MemoryConfig::default()
    });
    let cfg = fbm::agents::fb::FbConfig {
        archi: Archi {
            z_dim: 4,
            preprocessor_dim: 6,
            forward_hidden: 10,
            backward_hidden: 10,
            actor_hidden: 10,
        },
        batch_size: n,
        lr: 1e-2,
        ..fbm::agents::fb::FbConfig::default()
    };
    (inputs, cfg)
}

/// The σ-linears of a transformer memory: `(Wᵀ [in, out] as Burn stores it, u [out], v [in])` in f64.
fn sigma_state<Bk: Backend>(
    e: &fbm::nn::memory::Encoder<Bk>,
) -> Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let fbm::nn::memory::Encoder::Transformer(t) = e else {
        panic!("a transformer memory")
    };
    let l = &t.layer;
    [&l.qkv, &l.out, &l.ff1, &l.ff2]
        .iter()
        .map(|s| (f64s(s.weight.val()), f64s(s.u.val()), f64s(s.v.val())))
        .collect()
}

/// One power-iteration step written out: `v = unit(W u)` over Wᵀ `[in, out]` stored row-major, then
/// `u = unit(W v)`: returns (u, v).
fn power_direct(wt: &[f64], u: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (o, i) = (u.len(), wt.len() / u.len());
    let unit = |x: Vec<f64>| {
        let n = x.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-12);
        x.into_iter().map(|a| a / n).collect::<Vec<f64>>()
    };
    let un = unit(u.to_vec());
    let v = unit(
        (0..i)
            .map(|r| (0..o).map(|c| wt[r * o + c] * un[c]).sum())
            .collect(),
    );
    let u = unit(
        (0..o)
            .map(|c| (0..i).map(|r| wt[r * o + c] * v[r]).sum())
            .collect(),
    );
    (u, v)
}

fn assert_uv(got: &[(Vec<f64>, Vec<f64>, Vec<f64>)], want: &[(Vec<f64>, Vec<f64>)], what: &str) {
    for (k, ((_, u, v), (wu, wv))) in got.iter().zip(want).enumerate() {
        for (a, b) in u.iter().zip(wu).chain(v.iter().zip(wv)) {
            assert!(
                (a - b).abs() < 1e-5,
                "{what}, σ-linear {k}: {a} against {b}"
            );
        }
    }
}

/// `steps` written-out power steps from each σ-linear's (W, u): the weights `w_from` (another copy's, e.g.
/// after an optimiser step) where given.
fn stepped(
    s: &[(Vec<f64>, Vec<f64>, Vec<f64>)],
    w_from: &[(Vec<f64>, Vec<f64>, Vec<f64>)],
    steps: usize,
) -> Vec<(Vec<f64>, Vec<f64>)> {
    s.iter()
        .zip(w_from)
        .map(|((_, u, v), (w, _, _))| {
            let (mut u, mut v) = (u.clone(), v.clone());
            for _ in 0..steps {
                (u, v) = power_direct(w, &u);
            }
            (u, v)
        })
        .collect()
}

/// The reference's training schedule of the σ-reparameterisation (algorithms §5.8, §9 item 21), checked
/// against power steps written out here: each network runs one power step before each of its forward passes
/// of an update (B: z mixing and B(g'); the actor: the target action and the actor loss; F: the FB loss, then
/// the actor loss after F's optimiser step; each target once), and Polyak averaging leaves the targets' u and
/// v alone. fbm's earlier schedule: one step of the online networks, u and v averaged into the targets.
#[test]
fn training_runs_the_power_schedule_asked_for() {
    let _serial = common::serial();
    use fbm::agents::fb::FbAgent;
    use fbm::nn::memory::Power;
    let (n, od, ad) = (8, 5, 2);
    let dev = Default::default();
    for power in [Power::EveryForward, Power::PerUpdate] {
        let (inputs, cfg) = tiny_transformer_fbm(
            TransformerConfig {
                dropout: 0.0,
                power,
                ..TransformerConfig::default()
            },
            n,
        );
        let mut agent = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 3, &dev);
        let mut fused = fbm::agents::fb::fused::FusedFb::from_agent(&agent);
        let mut rng = StdRng::seed_from_u64(4);
        // the targets start as copies; after the update the online u has moved two steps and the target's
        // one, so an average of u into the target would show
        let f_bar0 = sigma_state(&agent.f_target.sa);
        let (f0, b0, a0) = (
            sigma_state(&agent.model.nets.f.sa),
            sigma_state(&agent.model.nets.b.enc),
            sigma_state(&agent.model.actor.s),
        );
        let x = fbm::bench::random_fb_inputs(inputs, n, od, ad, &mut rng);
        let noise = cfg.draw_noise(n, cfg.archi.z_dim, ad, &mut rng);
        agent.step(&x, &noise);
        fused.step(&x, &noise);
        let mut from_fused = FbAgent::<B>::with_inputs(cfg, inputs, od, ad, od, 9, &dev);
        fused.export_into(&mut from_fused);
        for (engine, agent) in [("burn", &agent), ("fused", &from_fused)] {
            let (f1, b1, a1) = (
                sigma_state(&agent.model.nets.f.sa),
                sigma_state(&agent.model.nets.b.enc),
                sigma_state(&agent.model.actor.s),
            );
            let (f_bar1, b_bar1) = (
                sigma_state(&agent.f_target.sa),
                sigma_state(&agent.b_target.enc),
            );
            let ctx = format!("{engine} {power:?}");
            match power {
                Power::EveryForward => {
                    assert_uv(&b1, &stepped(&b0, &b0, 2), &format!("{ctx} B"));
                    assert_uv(&a1, &stepped(&a0, &a0, 2), &format!("{ctx} actor"));
                    let once = stepped(&f0, &f0, 1);
                    let once: Vec<_> = once
                        .into_iter()
                        .zip(&f0)
                        .map(|((u, v), (w, _, _))| (w.clone(), u, v))
                        .collect();
                    assert_uv(&f1, &stepped(&once, &f1, 1), &format!("{ctx} F"));
                    assert_uv(
                        &f_bar1,
                        &stepped(&f_bar0, &f_bar0, 1),
                        &format!("{ctx} F target"),
                    );
                    assert_uv(&b_bar1, &stepped(&b0, &b0, 1), &format!("{ctx} B target"));
                }
                Power::PerUpdate => {
                    assert_uv(&b1, &stepped(&b0, &b0, 1), &format!("{ctx} B"));
                    assert_uv(&a1, &stepped(&a0, &a0, 1), &format!("{ctx} actor"));
                    assert_uv(&f1, &stepped(&f0, &f0, 1), &format!("{ctx} F"));
                    // averaged: (1 − τ) ū + τ u
                    let tau = cfg.tau;
                    let avg: Vec<(Vec<f64>, Vec<f64>)> = f_bar0
                        .iter()
                        .zip(&f1)
                        .map(|((_, tu, tv), (_, u, v))| {
                            let mix = |a: &[f64], b: &[f64]| -> Vec<f64> {
                                a.iter()
                                    .zip(b)
                                    .map(|(x, y)| (1.0 - tau) * x + tau * y)
                                    .collect()
                            };
                            (mix(tu, u), mix(tv, v))
                        })
                        .collect();
                    assert_uv(&f_bar1, &avg, &format!("{ctx} F target"));
                }
            }
        }
    }
}

/// The reference's train mode: a training copy applies dropout in every forward pass, off the autodiff graph
/// too (the targets, z mixing's B, the target action); an inference copy, and fbm's earlier mode, only on
/// the graph (none on a plain backend).
#[test]
fn train_mode_copies_apply_dropout_off_the_graph() {
    let _serial = common::serial();
    use fbm::agents::fb::FbAgent;
    let (n, step_dim, out, l) = (4, 3, 5, 6);
    let enc = small_encoder::<I>(step_dim, out, 0.5, 1);
    let mut rng = StdRng::seed_from_u64(3);
    let x: Vec<f32> = (0..n * l * step_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let t_last = [5usize, 6, 7, 8];
    let run = |e: &TransformerEncoder<I>| vals(e.forward(t(&x, [n, l * step_dim]), &t_last));
    assert_eq!(run(&enc), run(&enc), "an inference copy draws no masks");
    let train = enc.clone().train_mode(true);
    assert_ne!(
        run(&train),
        run(&train),
        "a training copy draws masks in every pass"
    );
    assert_eq!(run(&train.train_mode(false)), run(&enc));

    for train_mode_dropout in [true, false] {
        let (inputs, cfg) = tiny_transformer_fbm(
            TransformerConfig {
                train_mode_dropout,
                ..TransformerConfig::default()
            },
            4,
        );
        let agent = FbAgent::<B>::with_inputs(cfg, inputs, 5, 2, 5, 3, &Default::default());
        let goals: Vec<f32> = (0..4 * 3 * 7)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let b_bar = |_: ()| {
            vals(
                agent
                    .b_target
                    .forward(Windows::at(t(&goals, [4, 21]), Some(&[3, 4, 5, 6]))),
            )
        };
        assert_eq!(
            b_bar(()) != b_bar(()),
            train_mode_dropout,
            "target B's passes draw masks exactly in train mode"
        );
    }
}
