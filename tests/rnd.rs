//! The RND collector (environments §9): the Burn update against the losses written out in float64 from the
//! networks' weights, the fused engine's update against Burn's step by step, the fused BatchNorm's backward
//! against autodiff, the running statistics against Chan's formula, orthogonal initialisation, and the
//! collection run's exact resume after a real kill (`fbm collect` killed, rerun, the same file as an
//! uninterrupted run).

use crate::common;

use burn::backend::{Autodiff, NdArray};
use burn::module::AutodiffModule;
use burn::nn::{LayerNorm, Linear};
use fbm::agents::rnd::fused::FusedRnd;
use fbm::agents::rnd::{
    Explorer, RndAgent, RndBatch, RndConfig, RndNoise, RunningMeanStd, rnd_input,
};
use fbm::nn::fused::burn_io::parameters;
use fbm::nn::fused::layers::BatchNorm;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use common::{rows, t, vals};

type B = Autodiff<NdArray>;
type I = NdArray;

const OD: usize = 7;
const AD: usize = 3;

fn small(batch: usize) -> RndConfig {
    RndConfig {
        hidden: 24,
        rnd_rep_dim: 10,
        batch,
        lr: 1e-3,
        ..RndConfig::default()
    }
}

fn batch(n: usize, rng: &mut StdRng) -> RndBatch {
    let mut g = |k: usize, s: f32| -> Vec<f32> {
        (0..k)
            .map(|_| s * rng.sample::<f32, _>(StandardNormal))
            .collect()
    };
    RndBatch {
        n,
        obs: g(n * OD, 2.0),
        action: g(n * AD, 0.5).iter().map(|a| a.clamp(-1.0, 1.0)).collect(),
        next_obs: g(n * OD, 2.0),
    }
}

// ------------------------------------------------------------------------------------------------ float64

fn linear(l: &Linear<I>, x: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let w = rows(l.weight.val()); // [in, out]
    let b = vals(l.bias.as_ref().unwrap().val());
    x.iter()
        .map(|r| {
            (0..b.len())
                .map(|j| b[j] as f64 + r.iter().zip(&w).map(|(xi, wi)| xi * wi[j]).sum::<f64>())
                .collect()
        })
        .collect()
}

fn layer_norm(ln: &LayerNorm<I>, x: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
    let g = vals(ln.gamma.val());
    let b = vals(ln.beta.as_ref().unwrap().val());
    x.into_iter()
        .map(|r| {
            let m = r.iter().sum::<f64>() / r.len() as f64;
            let v = r.iter().map(|x| (x - m).powi(2)).sum::<f64>() / r.len() as f64;
            r.iter()
                .enumerate()
                .map(|(j, x)| (x - m) / (v + 1e-5).sqrt() * g[j] as f64 + b[j] as f64)
                .collect()
        })
        .collect()
}

fn map(x: Vec<Vec<f64>>, f: fn(f64) -> f64) -> Vec<Vec<f64>> {
    x.into_iter()
        .map(|r| r.into_iter().map(f).collect())
        .collect()
}

fn relu(x: f64) -> f64 {
    x.max(0.0)
}

fn split(v: &[f32], c: usize) -> Vec<Vec<f64>> {
    v.chunks(c)
        .map(|r| r.iter().map(|&x| x as f64).collect())
        .collect()
}

fn actor64(a: &fbm::agents::rnd::RndActor<I>, obs: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let h = map(layer_norm(&a.ln, linear(&a.l1, obs)), f64::tanh);
    let h = map(linear(&a.l2, &h), relu);
    map(linear(&a.l3, &h), f64::tanh)
}

/// `clip(μ(s) + noise)` inside (-1, 1).
fn smoothed(a: &fbm::agents::rnd::RndActor<I>, obs: &[Vec<f64>], noise: &[f32]) -> Vec<Vec<f64>> {
    actor64(a, obs)
        .iter()
        .zip(split(noise, AD))
        .map(|(m, e)| {
            m.iter()
                .zip(e)
                .map(|(m, e)| (m + e).clamp(-1.0 + 1e-6, 1.0 - 1e-6))
                .collect()
        })
        .collect()
}

fn critic64(
    c: &fbm::agents::rnd::RndCritic<I>,
    obs: &[Vec<f64>],
    act: &[Vec<f64>],
) -> (Vec<f64>, Vec<f64>) {
    let x: Vec<Vec<f64>> = obs
        .iter()
        .zip(act)
        .map(|(o, a)| o.iter().chain(a).copied().collect())
        .collect();
    let h = map(layer_norm(&c.ln, linear(&c.trunk, &x)), f64::tanh);
    let q1 = linear(&c.q1_out, &map(linear(&c.q1_hidden, &h), relu));
    let q2 = linear(&c.q2_out, &map(linear(&c.q2_hidden, &h), relu));
    (
        q1.iter().map(|r| r[0]).collect(),
        q2.iter().map(|r| r[0]).collect(),
    )
}

fn mlp64(m: &fbm::nn::Mlp<I>, x: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let (lins, ln, relu_out) = m.parts();
    assert!(ln.is_none() && !relu_out);
    let mut h = x.to_vec();
    for (k, l) in lins.iter().enumerate() {
        h = linear(l, &h);
        if k + 1 < lins.len() {
            h = map(h, relu);
        }
    }
    h
}

/// BatchNorm (biased variance, ε 1e-5) and the clamp, per column.
fn rnd_input64(x: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let (n, d) = (x.len(), x[0].len());
    let mut out = x.to_vec();
    for j in 0..d {
        let m = x.iter().map(|r| r[j]).sum::<f64>() / n as f64;
        let v = x.iter().map(|r| (r[j] - m).powi(2)).sum::<f64>() / n as f64;
        for i in 0..n {
            out[i][j] = ((x[i][j] - m) / (v + 1e-5).sqrt()).clamp(-5.0, 5.0);
        }
    }
    out
}

fn row_mse(a: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<f64> {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.iter().zip(y).map(|(u, v)| (u - v).powi(2)).sum::<f64>() / x.len() as f64)
        .collect()
}

fn close(what: &str, got: f64, want: f64, tol: f64) {
    assert!(
        (got - want).abs() <= tol * (1.0 + want.abs()),
        "{what}: {got} against {want}"
    );
}

#[test]
fn burn_update_matches_the_losses_written_out() {
    let _g = common::serial();
    let cfg = small(16);
    let dev = Default::default();
    let mut agent = RndAgent::<B>::new(cfg.clone(), OD, AD, 3, &dev);
    let mut rng = StdRng::seed_from_u64(5);
    // two updates: the second sees non-trivial Adam states and running statistics
    for _ in 0..2 {
        let b = batch(cfg.batch, &mut rng);
        let noise = RndNoise::draw(cfg.batch, AD, &cfg, &mut rng);
        let (actor0, critic0, target0, pred0) = (
            agent.actor.valid(),
            agent.critic.valid(),
            agent.critic_target.clone(),
            agent.predictor.valid(),
        );
        let rms0 = agent.stats();
        let m = agent.update(&b, &noise);

        let obs = split(&b.obs, OD);
        let x = rnd_input64(&obs);
        let target_features = mlp64(&agent.rnd_target, &x);
        let rnd_loss = row_mse(&target_features, &mlp64(&pred0, &x))
            .iter()
            .sum::<f64>()
            / b.n as f64;
        close("rnd loss", m.rnd_loss as f64, rnd_loss, 1e-4);
        // the intrinsic reward: the updated predictor's errors over the merged running deviation
        let err = row_mse(&target_features, &mlp64(&agent.predictor.valid(), &x));
        let (n, mean) = (b.n as f64, err.iter().sum::<f64>() / b.n as f64);
        let var = err.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let delta = mean - rms0.mean;
        let total = rms0.count + n;
        let s = (rms0.var * rms0.count + var * n + delta * delta * rms0.count * n / total) / total;
        let r_int: Vec<f64> = err.iter().map(|e| e / (s.sqrt() + 1e-8)).collect();
        close("reward std", m.reward_std as f64, s.sqrt(), 1e-4);
        close(
            "intrinsic reward",
            m.intrinsic_reward as f64,
            r_int.iter().sum::<f64>() / n,
            1e-4,
        );

        // the critic: γ³ min of the target heads at (s', clip(μ(s') + ε')), from the weights before the step
        let next_obs = split(&b.next_obs, OD);
        let next_action = smoothed(&actor0, &next_obs, &noise.next_action);
        let (tq1, tq2) = critic64(&target0, &next_obs, &next_action);
        let g3 = 0.99f64.powi(3);
        let target_q: Vec<f64> = (0..b.n)
            .map(|i| r_int[i] + g3 * tq1[i].min(tq2[i]))
            .collect();
        let (q1, q2) = critic64(&critic0, &obs, &split(&b.action, AD));
        let critic_loss = (0..b.n)
            .map(|i| (q1[i] - target_q[i]).powi(2) + (q2[i] - target_q[i]).powi(2))
            .sum::<f64>()
            / n;
        close("critic loss", m.critic_loss as f64, critic_loss, 1e-3);
        close("q1", m.q1 as f64, q1.iter().sum::<f64>() / n, 1e-4);
        // the actor: the actor before its step through the critic after its step
        let action = smoothed(&actor0, &obs, &noise.actor_action);
        let (p1, p2) = critic64(&agent.critic.valid(), &obs, &action);
        let actor_loss = -(0..b.n).map(|i| p1[i].min(p2[i])).sum::<f64>() / n;
        close("actor loss", m.actor_loss as f64, actor_loss, 1e-4);
        // the target critic moved by τ toward the updated critic
        let (t_now, c_now, t_before) = (
            parameters(&agent.critic_target),
            parameters(&agent.critic.valid()),
            parameters(&target0),
        );
        for ((a, c), b0) in t_now.iter().zip(&c_now).zip(&t_before) {
            close(
                "target critic",
                *a as f64,
                0.99 * *b0 as f64 + 0.01 * *c as f64,
                1e-5,
            );
        }
    }
}

#[test]
fn fused_update_matches_burn_step_by_step() {
    let _g = common::serial();
    let cfg = small(32);
    let dev = Default::default();
    let mut burn_agent = RndAgent::<B>::new(cfg.clone(), OD, AD, 11, &dev);
    let mut fused = FusedRnd::from_agent(RndAgent::<B>::new(cfg.clone(), OD, AD, 11, &dev));
    let mut rng = StdRng::seed_from_u64(2);
    for step in 0..4 {
        let b = batch(cfg.batch, &mut rng);
        let noise = RndNoise::draw(cfg.batch, AD, &cfg, &mut rng);
        let mb = burn_agent.update(&b, &noise);
        let mf = fused.update(&b, &noise);
        for ((name, x), (_, y)) in mb.named().0.iter().zip(&mf.named().0) {
            close(&format!("step {step} {name}"), *y as f64, *x as f64, 2e-4);
        }
        let acting: Vec<f32> = (0..2 * AD)
            .map(|_| 0.2 * rng.sample::<f32, _>(StandardNormal))
            .collect();
        let obs = &b.obs[..2 * OD];
        for (x, y) in burn_agent
            .act(obs, &acting)
            .iter()
            .zip(fused.act(obs, &acting))
        {
            close("action", y as f64, *x as f64, 1e-4);
        }
    }
    // the weights, targets and Adam moments, through the export that checkpoints use
    let f = fused.export();
    let pairs = [
        (
            "actor",
            parameters(&burn_agent.actor.valid()),
            parameters(&f.actor.valid()),
        ),
        (
            "critic",
            parameters(&burn_agent.critic.valid()),
            parameters(&f.critic.valid()),
        ),
        (
            "critic target",
            parameters(&burn_agent.critic_target),
            parameters(&f.critic_target),
        ),
        (
            "predictor",
            parameters(&burn_agent.predictor.valid()),
            parameters(&f.predictor.valid()),
        ),
        (
            "rnd target",
            parameters(&burn_agent.rnd_target),
            parameters(&f.rnd_target),
        ),
    ];
    for (what, a, b) in pairs {
        assert_eq!(a.len(), b.len());
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-4, "{what}: largest difference {worst}");
    }
    // Burn keeps them on the device in float32, the fused engine on the host in float64
    let (rms_burn, rms_fused) = (burn_agent.stats(), fused.stats());
    close("running count", rms_fused.count, rms_burn.count, 1e-6);
    close("running mean", rms_fused.mean, rms_burn.mean, 1e-5);
    close("running variance", rms_fused.var, rms_burn.var, 1e-4);
}

#[test]
fn fused_batch_norm_matches_autodiff() {
    let _serial = common::serial();
    let (n, d) = (9, 4);
    let mut rng = StdRng::seed_from_u64(1);
    let x: Vec<f32> = (0..n * d)
        .map(|_| 3.0 * rng.sample::<f32, _>(StandardNormal) + 1.0)
        .collect();
    let dy: Vec<f32> = (0..n * d)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    let bn = BatchNorm { dim: d, eps: 1e-5 };
    let (y, cache) = bn.forward(&x, n);
    let dx = bn.backward(&cache, &dy, n);
    // Burn: the same normalisation (rnd_input without the clamp's effect: |x̂| < 5 here)
    let xt = t::<B, 2>(&x, [n, d]).require_grad();
    let yt = rnd_input(xt.clone());
    let loss = (yt.clone() * t::<B, 2>(&dy, [n, d])).sum();
    let grads = loss.backward();
    let dx_burn = vals(xt.grad(&grads).unwrap());
    for (a, b) in y.iter().zip(vals(yt)) {
        assert!((a - b).abs() < 1e-5, "forward: {a} against {b}");
    }
    for (a, b) in dx.iter().zip(&dx_burn) {
        assert!((a - b).abs() < 1e-4, "backward: {a} against {b}");
    }
}

#[test]
fn running_statistics_follow_chan_from_the_prior() {
    let _serial = common::serial();
    let mut rms = RunningMeanStd::default();
    let a = [1.0f32, 2.0, 4.0];
    let b = [0.5f32, 0.5, 3.0, 7.0];
    rms.update(&a);
    rms.update(&b);
    // by hand: prior (mean 0, var 1, n 1e-4), batch a (mean 7/3, unbiased var 7/3), then batch b
    let (n0, m0, s0) = (1e-4f64, 0.0f64, 1.0f64);
    let (ma, va) = (7.0 / 3.0, 7.0 / 3.0);
    let n1 = n0 + 3.0;
    let m1 = m0 + (ma - m0) * 3.0 / n1;
    let s1 = (s0 * n0 + va * 3.0 + (ma - m0).powi(2) * n0 * 3.0 / n1) / n1;
    let mb = 11.0 / 4.0;
    let vb = [0.5f64, 0.5, 3.0, 7.0]
        .iter()
        .map(|x| (x - mb).powi(2))
        .sum::<f64>()
        / 3.0;
    let n2 = n1 + 4.0;
    let m2 = m1 + (mb - m1) * 4.0 / n2;
    let s2 = (s1 * n1 + vb * 4.0 + (mb - m1).powi(2) * n1 * 4.0 / n2) / n2;
    close("count", rms.count, n2, 1e-12);
    close("mean", rms.mean, m2, 1e-12);
    close("var", rms.var, s2, 1e-12);
}

#[test]
fn initialisation_is_orthogonal_with_zero_biases() {
    let _g = common::serial();
    let agent = RndAgent::<B>::new(small(4), OD, AD, 0, &Default::default());
    let critic = agent.critic.valid();
    for l in [&critic.q1_hidden, &critic.trunk] {
        let w = rows(l.weight.val()); // [in, out]
        let (i, o) = (w.len(), w[0].len());
        // the smaller side's vectors are orthonormal
        let gram = |a: usize, b: usize| -> f64 {
            if i >= o {
                (0..i).map(|r| w[r][a] * w[r][b]).sum()
            } else {
                (0..o).map(|c| w[a][c] * w[b][c]).sum()
            }
        };
        for a in 0..i.min(o) {
            for b in 0..i.min(o) {
                let want = if a == b { 1.0 } else { 0.0 };
                assert!(
                    (gram(a, b) - want).abs() < 1e-4,
                    "Gram[{a},{b}] = {}",
                    gram(a, b)
                );
            }
        }
        assert!(
            vals(l.bias.as_ref().unwrap().val())
                .iter()
                .all(|b| *b == 0.0)
        );
    }
    let (lins, _, _) = agent.rnd_target.parts();
    assert!(
        vals(lins[0].bias.as_ref().unwrap().val())
            .iter()
            .all(|b| *b == 0.0)
    );
}

// ------------------------------------------------------------------------------------------------ the run

fn collect_args(out: &std::path::Path, seed: &str) -> Vec<String> {
    collect_args_on(out, seed, "fused", 6000)
}

fn collect_args_on(out: &std::path::Path, seed: &str, backend: &str, steps: usize) -> Vec<String> {
    let steps = steps.to_string();
    [
        "collect",
        "--agent",
        "rnd",
        "--backend",
        backend,
        "--domain",
        "walker",
        "--steps",
        &steps,
        "--hidden",
        "32",
        "--batch",
        "32",
        "--seed-steps",
        "1500",
        "--checkpoint-episodes",
        "1",
        "--seed",
        seed,
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([out.display().to_string()])
    .collect()
}

fn run_fbm(args: &[String]) -> std::process::Output {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    common::fbm(&a)
}

/// Runs the collection of `args_for(out)` whole and killed (SIGKILL) once two episodes are checkpointed, then
/// resumed; the two files must be the same bytes.
fn killed_and_resumed(dir: &std::path::Path, args_for: impl Fn(&std::path::Path) -> Vec<String>) {
    let (whole, cut) = (dir.join("whole.parquet"), dir.join("cut.parquet"));
    common::ok(&run_fbm(&args_for(&whole)));

    let args = args_for(&cut);
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut child = common::fbm_command(&a).spawn().unwrap();
    let state = dir.join("cut.parquet.collecting/checkpoint/state.json");
    let t0 = std::time::Instant::now();
    loop {
        let done = std::fs::read_to_string(&state)
            .ok()
            .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
            .and_then(|v| v["episodes"].as_u64())
            .unwrap_or(0);
        if done >= 2 {
            break;
        }
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint after 120 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!cut.exists(), "the killed run wrote no dataset");

    let o = run_fbm(&args);
    common::ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("resumed from episode"), "{err}");
    assert!(
        !dir.join("cut.parquet.collecting").exists(),
        "the working folder is removed"
    );
    let (a, b) = (
        fbm::data::store::load(&whole).unwrap(),
        fbm::data::store::load(&cut).unwrap(),
    );
    assert!(a.episodes() > 2);
    assert!(
        a == b,
        "the resumed dataset differs from the uninterrupted one"
    );
    assert_eq!(
        std::fs::read(&whole).unwrap(),
        std::fs::read(&cut).unwrap(),
        "files differ"
    );
}

#[test]
fn a_killed_collection_resumes_to_the_same_file() {
    let _serial = common::serial();
    let dir = common::tmpdir("rnd-resume");
    killed_and_resumed(&dir, |out| collect_args(out, "3"));
    let whole = dir.join("whole.parquet");
    assert_eq!(fbm::data::store::load(&whole).unwrap().episodes(), 6);

    // another seed explores differently; an existing output is never overwritten
    let o = run_fbm(&collect_args(&whole, "4"));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already exists"));
}

/// On a Burn engine the intrinsic reward's running statistics live on the device between checkpoints: a
/// resumed ndarray collection must still end with the same file (the checkpoint's `state.json` holds them).
#[test]
fn a_killed_burn_collection_resumes_to_the_same_file() {
    let _serial = common::serial();
    let dir = common::tmpdir("rnd-resume-burn");
    killed_and_resumed(&dir, |out| collect_args_on(out, "5", "ndarray", 4000));
}

#[test]
fn bad_collection_settings_end_in_one_sentence() {
    let _serial = common::serial();
    let dir = common::tmpdir("rnd-bad");
    let out = dir.join("x.parquet");
    let o = run_fbm(&collect_args_on(&out, "0", "fused", 1500));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("multiple of 1000"), "{err}");
    // an unfinished collection with other settings is refused, not mixed
    std::fs::create_dir_all(dir.join("x.parquet.collecting")).unwrap();
    let mut spec = fbm::collect::rnd::RndCollectSpec {
        steps: 6000,
        seed: 9,
        checkpoint_episodes: 1,
        ..fbm::collect::rnd::RndCollectSpec::new(fbm::env::Domain::Walker, out.clone())
    };
    spec.rnd.hidden = 32;
    std::fs::write(
        dir.join("x.parquet.collecting/spec.json"),
        serde_json::to_string(&spec).unwrap(),
    )
    .unwrap();
    let o = run_fbm(&collect_args(&out, "0"));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("other settings"), "{err}");
    assert!(!out.exists());
    // a config key that does not exist
    let cfg = dir.join("c.toml");
    std::fs::write(
        &cfg,
        "domain = \"walker\"\nsteps = 1000\nout = \"y.parquet\"\n[rnd]\nhiden = 3\n",
    )
    .unwrap();
    let o = common::fbm(&["collect", "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("hiden") && err.contains("c.toml"), "{err}");
}

#[test]
fn training_collects_a_missing_rnd_dataset_first() {
    let _serial = common::serial();
    let dir = common::tmpdir("rnd-train");
    let collect_cfg = dir.join("collect.toml");
    std::fs::write(
        &collect_cfg,
        "domain = \"cheetah\"\nsteps = 1000\nout = \"ignored.parquet\"\n[rnd]\nhidden = 32\nrnd_rep_dim = 16\nbatch = 32\nseed_steps = 1200\n",
    )
    .unwrap();
    let cfg = common::tiny_config(&dir, 10, 10).replace(
        "collect = { agent = \"random\", episodes = 2, seed = 1 }",
        &format!(
            "collect = {{ agent = \"rnd\", episodes = 2, seed = 1, config = \"{}\" }}",
            collect_cfg.display()
        ),
    );
    assert!(cfg.contains("agent = \"rnd\""));
    let path = dir.join("train.toml");
    std::fs::write(&path, cfg).unwrap();
    common::train(&path, &dir.join("run"), &[]);
    let ds = fbm::data::store::load(&dir.join("data.parquet")).unwrap();
    assert_eq!(
        (ds.episodes(), ds.meta.collector.as_str(), ds.meta.seed),
        (2, "rnd", Some(1))
    );
    // the entry's episodes, seed and path won over the collection config's
    assert!(!dir.join("ignored.parquet").exists());
    // the same data as `fbm collect` with those settings: seed 1200 steps uniform, then the agent
    let direct = dir.join("direct.parquet");
    common::ok(&common::fbm(&[
        "collect",
        "--config",
        collect_cfg.to_str().unwrap(),
        "--steps",
        "2000",
        "--seed",
        "1",
        "--out",
        direct.to_str().unwrap(),
    ]));
    assert!(fbm::data::store::load(&direct).unwrap() == ds);
}

/// `fbm dataset head`: the first episodes of an RND collection — finished, or still in its working folder —
/// are byte for byte the file a shorter collection of the same settings writes (every draw of env step k is
/// seeded by (seed, k), and nothing depends on the run's length), so a 200-episode dataset is the head of a
/// 1000-episode one.
#[test]
fn the_head_of_a_long_collection_is_the_short_collection() {
    let _serial = common::serial();
    let dir = common::tmpdir("rnd-head");
    let (short, long) = (dir.join("short.parquet"), dir.join("long.parquet"));
    common::ok(&run_fbm(&collect_args_on(&short, "6", "fused", 3000)));

    // the long one, killed once its working folder holds at least 4 checkpointed episodes
    let args = collect_args_on(&long, "6", "fused", 6000);
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut child = common::fbm_command(&a).spawn().unwrap();
    let work = dir.join("long.parquet.collecting");
    let state = work.join("checkpoint/state.json");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&state)
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .and_then(|v| v["episodes"].as_u64())
        .unwrap_or(0)
        < 4
    {
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint after 120 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let head = |src: &std::path::Path, n: &str, out: &std::path::Path| {
        common::fbm(&[
            "dataset",
            "head",
            src.to_str().unwrap(),
            "--episodes",
            n,
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let from_work = dir.join("from_work.parquet");
    common::ok(&head(&work, "3", &from_work));
    let want = std::fs::read(&short).unwrap();
    assert_eq!(
        std::fs::read(&from_work).unwrap(),
        want,
        "head of the working folder"
    );

    // finished, the long collection's head is the same file again
    common::ok(&run_fbm(&args));
    let from_file = dir.join("from_file.parquet");
    common::ok(&head(&long, "3", &from_file));
    assert_eq!(
        std::fs::read(&from_file).unwrap(),
        want,
        "head of the finished file"
    );
    assert_eq!(fbm::data::store::load(&long).unwrap().episodes(), 6);

    // more episodes than there are, zero, or the source as its own output: one sentence, no file
    let o = head(&long, "7", &dir.join("seven.parquet"));
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("holds 6 episodes, fewer than the 7"), "{err}");
    assert!(!dir.join("seven.parquet").exists());
    assert_eq!(
        head(&long, "0", &dir.join("zero.parquet")).status.code(),
        Some(2)
    );
    let o = head(&long, "2", &long);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("names the source itself"));
    assert_eq!(fbm::data::store::load(&long).unwrap().episodes(), 6);
}
