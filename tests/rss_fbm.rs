//! FB-M's memory stays flat over many updates (the GRU's L-step unrolls build the largest autodiff graphs of
//! any agent): every forward pass not followed by `backward()` runs on `.valid()` or detached tensors. Its own
//! test binary, so that no other test's allocations share the process.

mod common;
use common::rss_kb;

use burn::backend::{Autodiff, NdArray};
use fbm::agents::core::nets::{Archi, Inputs, MemoryConfig};
use fbm::agents::fb::fused::FusedFb;
use fbm::agents::fb::{FbAgent, FbConfig};
use rand::SeedableRng;

/// 2,000 FB-M updates (GRU memory on F, B and π, L = L_B = 8): resident memory grows by less than 5% after
/// 500 updates of warm-up, on Burn's autodiff and on the fused engine.
#[test]
#[ignore = "slow (about 200 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_fbm_memory_stays_flat_over_2000_updates() {
    let (n, od, ad) = (32, 17, 6);
    let cfg = FbConfig {
        archi: Archi {
            z_dim: 8,
            preprocessor_dim: 64,
            forward_hidden: 64,
            backward_hidden: 64,
            actor_hidden: 64,
        },
        batch_size: n,
        ..FbConfig::default()
    };
    let inputs = Inputs::Memory(MemoryConfig {
        l: 8,
        l_b: 8,
        gru_dim: 32,
        ..MemoryConfig::default()
    });
    let dev = Default::default();
    let mut agent = FbAgent::<Autodiff<NdArray>>::with_inputs(cfg, inputs, od, ad, od, 0, &dev);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let x = fbm::bench::random_fb_inputs(inputs, n, od, ad, &mut rng);
    for fused in [false, true] {
        let mut engine = fused.then(|| FusedFb::from_agent(&agent));
        let mut after_warmup = 0;
        for i in 0..2000 {
            let noise = cfg.draw_noise(n, 8, ad, &mut rng);
            match &mut engine {
                Some(e) => e.step(&x, &noise),
                None => agent.step(&x, &noise),
            };
            if i == 499 {
                after_warmup = rss_kb();
            }
        }
        let end = rss_kb();
        let growth = end as f64 / after_warmup as f64 - 1.0;
        let what = if fused { "fused" } else { "burn" };
        eprintln!(
            "FB-M {what}: RSS after 500 updates {after_warmup} kB, after 2000 {end} kB: growth {:.2}%",
            100.0 * growth
        );
        assert!(growth < 0.05, "{what}: RSS grew {:.1}%", 100.0 * growth);
    }
}
