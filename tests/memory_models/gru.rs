//! The GRU (`nn::memory::gru`, Enc_GRU of algorithms §5.3) against `torch.nn.GRU` (golden vectors from
//! `scripts/make_gru_golden.py`) and against a per-gate loop written here, forward and gradients; the fused
//! Enc_GRU's hand-written BPTT against Burn's autodiff.

use burn::backend::{Autodiff, NdArray};
use burn::module::{AutodiffModule, Param};
use burn::prelude::*;
use burn::tensor::activation::{sigmoid, tanh};
use fbm::nn::fused::burn_io::parameters;
use fbm::nn::fused::layers::ParamIndex;
use fbm::nn::fused::memory::{self as fused, InputGrad, Keep};
use fbm::nn::memory::{Gru, GruEncoder};
use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::common;
use common::{assert_close, param_grads, random, t, vals};

type B = Autodiff<NdArray>;

/// `[rows, cols]` row-major, transposed.
fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols)
        .flat_map(|c| (0..rows).map(move |r| v[r * cols + c]))
        .collect()
}

fn fixture() -> serde_json::Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/gru_torch.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn floats(v: &serde_json::Value, key: &str) -> Vec<f32> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The GRU loads `torch.nn.GRU`'s weights and gives its final hidden state (from zeros and from a given h0)
/// and its gradients, to f32 rounding.
#[test]
fn gru_matches_pytorch() {
    let _serial = common::serial();
    let g = fixture();
    let u = |k: &str| g[k].as_u64().unwrap() as usize;
    let (n, l, i, h) = (u("n"), u("l"), u("input"), u("hidden"));
    let dev = Default::default();
    let gru = Gru::<B>::from_pytorch(
        &floats(&g, "weight_ih"),
        &floats(&g, "weight_hh"),
        &floats(&g, "bias_ih"),
        &floats(&g, "bias_hh"),
        i,
        h,
        &dev,
    );
    let x = t::<B, 3>(&floats(&g, "x"), [n, l, i]).require_grad();
    let h_last = gru.forward(x.clone(), None);
    assert_close(&vals(h_last.clone()), &floats(&g, "h_last"), 1e-5, "h_L");
    let from_h0 = gru.forward(x.clone().detach(), Some(t(&floats(&g, "h0"), [n, h])));
    assert_close(
        &vals(from_h0),
        &floats(&g, "h_last_from_h0"),
        1e-5,
        "h_L from h0",
    );

    let grads = (h_last * t::<B, 2>(&floats(&g, "w_out"), [n, h]))
        .sum()
        .backward();
    let grad = |p: &Param<Tensor<B, 2>>| vals(p.grad(&grads).unwrap());
    let h3 = 3 * h;
    // Burn keeps weights [in, 3H]: PyTorch's transposed
    assert_close(
        &transpose(&grad(&gru.input.weight), i, h3),
        &floats(&g, "grad_weight_ih"),
        1e-5,
        "dW_ih",
    );
    assert_close(
        &transpose(&grad(&gru.hidden.weight), h, h3),
        &floats(&g, "grad_weight_hh"),
        1e-5,
        "dW_hh",
    );
    let bias_grad = |l: &burn::nn::Linear<B>| vals(l.bias.as_ref().unwrap().grad(&grads).unwrap());
    assert_close(
        &bias_grad(&gru.input),
        &floats(&g, "grad_bias_ih"),
        1e-5,
        "db_ih",
    );
    assert_close(
        &bias_grad(&gru.hidden),
        &floats(&g, "grad_bias_hh"),
        1e-5,
        "db_hh",
    );
    assert_close(
        &vals(x.grad(&grads).unwrap()),
        &floats(&g, "grad_x"),
        1e-5,
        "dx",
    );
}

/// The GRU (one input projection for every step, one hidden product per step, gates sliced from 3H) equals a
/// loop written here with a separate product per gate, forward and gradients; its initialisation is
/// PyTorch's U(±1/√H).
#[test]
fn gru_equals_a_per_gate_loop() {
    let _serial = common::serial();
    let (n, l, i, h) = (4, 6, 5, 7);
    let dev = Default::default();
    let gru = Gru::<B>::new(i, h, &dev);
    let k = 1.0 / (h as f32).sqrt();
    for v in parameters(&gru.valid()) {
        assert!(v.abs() <= k, "initial value {v} outside ±1/√H");
    }
    let mut rng = StdRng::seed_from_u64(3);
    let xv = random(n * l * i, &mut rng);
    let w_out = t::<B, 2>(&random(n * h, &mut rng), [n, h]);

    let x1 = t::<B, 3>(&xv, [n, l, i]).require_grad();
    let g1 = (gru.forward(x1.clone(), None) * w_out.clone())
        .sum()
        .backward();

    // the loop: r, z, n from their own column blocks of the weights
    let x2 = t::<B, 3>(&xv, [n, l, i]).require_grad();
    let (wi, wh) = (gru.input.weight.val(), gru.hidden.weight.val());
    let (bi, bh) = (
        gru.input.bias.as_ref().unwrap().val(),
        gru.hidden.bias.as_ref().unwrap().val(),
    );
    let block =
        |w: &Tensor<B, 2>, rows: usize, g: usize| w.clone().slice([0..rows, g * h..(g + 1) * h]);
    let bias = |b: &Tensor<B, 1>, g: usize| b.clone().slice([g * h..(g + 1) * h]).unsqueeze::<2>();
    let mut state = Tensor::<B, 2>::zeros([n, h], &dev);
    for step in 0..l {
        let xt = x2
            .clone()
            .slice([0..n, step..step + 1, 0..i])
            .reshape([n, i]);
        let gate = |g: usize, hv: &Tensor<B, 2>| {
            (
                xt.clone().matmul(block(&wi, i, g)) + bias(&bi, g),
                hv.clone().matmul(block(&wh, h, g)) + bias(&bh, g),
            )
        };
        let (ir, hr) = gate(0, &state);
        let (iz, hz) = gate(1, &state);
        let (inn, hn) = gate(2, &state);
        let r = sigmoid(ir + hr);
        let z = sigmoid(iz + hz);
        let cand = tanh(inn + r * hn);
        state = (z.clone().neg().add_scalar(1.0)) * cand + z * state;
    }
    let out2 = state.clone();
    let g2 = (state * w_out).sum().backward();
    let out1 = gru.forward(t::<B, 3>(&xv, [n, l, i]), None);
    assert_close(&vals(out1), &vals(out2), 1e-6, "h_L");
    assert_close(
        &vals(x1.grad(&g1).unwrap()),
        &vals(x2.grad(&g2).unwrap()),
        1e-5,
        "dx",
    );
    for (name, p) in [("W_ih", &gru.input.weight), ("W_hh", &gru.hidden.weight)] {
        assert_close(
            &vals(p.grad(&g1).unwrap()),
            &vals(p.grad(&g2).unwrap()),
            1e-5,
            name,
        );
    }
}

/// The fused Enc_GRU (per-step preprocessor, GRU, post-layer and ReLU) equals Burn's forward pass, and its
/// hand-written backward (BPTT over the window) equals Burn's autodiff: every parameter gradient, the input
/// gradient, and the newest step's input gradient alone.
#[test]
fn fused_gru_encoder_equals_burn_autodiff() {
    let _serial = common::serial();
    // one part of the batch on one thread, and three parts on a pool of three threads (`fused::Parts`)
    encoder_equals_burn_autodiff(5, 1);
    encoder_equals_burn_autodiff(40, 3);
}

fn encoder_equals_burn_autodiff(n: usize, threads: usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    assert_eq!(
        pool.install(|| fused::Parts::of(n)),
        fused::Parts::split(n, threads),
        "the parts the test means"
    );
    pool.install(|| encoder_on_this_pool(n));
}

fn encoder_on_this_pool(n: usize) {
    let (l, step, p, h, out) = (7, 6, 8, 9, 4);
    let dev = Default::default();
    for relu_out in [true, false] {
        // weights from a seeded generator: the same draw whatever test ran before in this process
        B::seed(&dev, 5);
        let enc = GruEncoder::<B>::new(step, p, h, out, relu_out, &dev);
        let ix = ParamIndex::of(&enc);
        let fused = fused::GruEncoder::from_burn(&enc, &ix);
        let w = parameters(&enc.valid());
        let mut rng = StdRng::seed_from_u64(11);
        let xv = random(n * l * step, &mut rng);
        let dy = random(n * out, &mut rng);

        let x = t::<B, 2>(&xv, [n, l * step]).require_grad();
        let y = enc.forward(x.clone());
        let grads = (y.clone() * t::<B, 2>(&dy, [n, out])).sum().backward();
        let burn_g = param_grads(&enc, &grads);

        let cache = fused.forward(&w, xv.clone(), n);
        assert_close(&cache.out, &vals(y), 1e-5, "output");
        let mut g = vec![0.0; ix.len];
        let dx = fused
            .backward(&w, Some(&mut g), &cache, dy.clone(), n, InputGrad::All)
            .unwrap();
        // 3e-4: the per-step preprocessor's gradients sum N·L rows in f32, in another order than Burn's; over
        // 30 weight draws per output head the worst difference was 4e-5 at N = 5 and 1.3e-4 at N = 40 (280
        // rows), growing with the rows summed and always in the preprocessor's parameters (rounding, where
        // a wrong recursion would be off by far more)
        assert_close(&g, &burn_g, 3e-4, "parameter gradients");
        let burn_dx = vals(x.grad(&grads).unwrap());
        assert_close(&dx, &burn_dx, 1e-4, "input gradient");
        // the newest step's last 2 inputs alone, without parameter gradients (one step of the recursion)
        let last = fused
            .backward(&w, None, &cache, dy.clone(), n, InputGrad::LastStep(2))
            .unwrap();
        let expect = common::last_cols(&burn_dx, l * step, 2);
        assert_close(&last, &expect, 1e-4, "newest step's input gradient");
        // a forward pass that kept the newest step alone gives the same output and the same gradient, and
        // one that kept nothing the same output
        let newest = fused.forward_keeping(&w, xv.clone(), n, Keep::NewestStep);
        assert_close(
            &newest.out,
            &cache.out,
            1e-6,
            "output, keeping the newest step",
        );
        let last_kept = fused
            .backward(&w, None, &newest, dy.clone(), n, InputGrad::LastStep(2))
            .unwrap();
        assert_close(
            &last_kept,
            &last,
            1e-6,
            "newest step's input gradient, keeping the newest step",
        );
        let nothing = fused.forward_keeping(&w, xv.clone(), n, Keep::Nothing);
        assert_close(&nothing.out, &cache.out, 1e-6, "output, keeping nothing");
    }
}
