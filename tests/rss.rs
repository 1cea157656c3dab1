//! Memory stays flat over many updates: every forward pass not followed by `backward()` runs on `.valid()` or
//! detached tensors, so no autodiff graph outlives its step. Its own test binary, so that no other test's
//! allocations share the process.

mod common;
use common::rss_kb;

use burn::backend::NdArray;

/// 5,000 updates: resident memory grows by less than 5% after warm-up (no autodiff graph kept alive).
#[test]
#[ignore = "slow (about 196 s): scripts/test.sh runs it; by hand: cargo test --release -- --ignored slow_"]
fn slow_memory_stays_flat_over_5000_updates() {
    use burn::backend::Autodiff;
    use fbm::agents::core::nets::Archi;
    use fbm::agents::core::step::FlatBatch;
    use fbm::agents::fb::{FbAgent, FbConfig};
    use rand::SeedableRng;
    let n = 32;
    let cfg = FbConfig {
        archi: Archi {
            z_dim: 8,
            preprocessor_dim: 128,
            forward_hidden: 128,
            backward_hidden: 128,
            actor_hidden: 128,
        },
        batch_size: n,
        ..FbConfig::default()
    };
    let dev = Default::default();
    let mut agent = FbAgent::<Autodiff<NdArray>>::new(cfg, 17, 6, 17, 0, &dev);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let batch = FlatBatch::random(n, 17, 6, 17, &mut rng);
    // Burn's agent, then the fused CPU step from the same state (sequentially: one process, one measurement
    // at a time)
    for fused in [false, true] {
        let mut engine = fused.then(|| fbm::agents::fb::fused::FusedFb::from_agent(&agent));
        let inputs = fbm::agents::core::step::StepInputs::flat(&batch, 17, 6);
        let mut after_warmup = 0;
        for i in 0..5000 {
            let noise = cfg.draw_noise(n, 8, 6, &mut rng);
            match &mut engine {
                Some(e) => e.step(&inputs, &noise),
                None => agent.update(&batch, &noise),
            };
            if i == 999 {
                after_warmup = rss_kb();
            }
        }
        let end = rss_kb();
        let growth = end as f64 / after_warmup as f64 - 1.0;
        let what = if fused { "fused" } else { "burn" };
        eprintln!(
            "{what}: RSS after 1000 updates {after_warmup} kB, after 5000 {end} kB: growth {:.2}%",
            100.0 * growth
        );
        assert!(growth < 0.05, "{what}: RSS grew {:.1}%", 100.0 * growth);
    }
}
