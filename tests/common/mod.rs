//! Helpers shared by the integration tests: temporary folders, the `fbm` binary, small FB configs.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use fbm::agents::core::nets::Archi;
use fbm::agents::fb::FbConfig;

/// Burn's ndarray backend draws initial weights and dropout masks from one process-wide generator
/// (`B::seed`), and the harness runs the suite's tests in parallel: every test that builds or trains a Burn
/// module in this process holds this lock, so each starts from the same weights in every run. (Tests that
/// only run the `fbm` binary need not.)
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A fresh, empty folder under the system temp dir, unique to this call: the tests of every module share one
/// process, and two of them may ask for the same name.
pub fn tmpdir(name: &str) -> PathBuf {
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let d = std::env::temp_dir().join(format!("fbm-test-{name}-{}-{k}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The `fbm` binary of this build, run in the repository root.
pub fn fbm_command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fbm"));
    c.args(args).current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

pub fn fbm(args: &[&str]) -> Output {
    fbm_command(args).output().unwrap()
}

/// Asserts that a command succeeded, showing its output otherwise.
pub fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `fbm train --config CFG --out OUT` with `--set` overrides.
pub fn train_output(cfg: &Path, out: &Path, set: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    for s in set {
        args.extend(["--set", s]);
    }
    fbm(&args)
}

/// [`train_output`], asserting that it succeeded.
pub fn train(cfg: &Path, out: &Path, set: &[&str]) {
    ok(&train_output(cfg, out, set));
}

/// FB with every width `w`, latent dimension `d` and batch `n` (the paper's other hyper-parameters).
pub fn small_fb(n: usize, d: usize, w: usize) -> FbConfig {
    FbConfig {
        archi: Archi {
            z_dim: d,
            preprocessor_dim: w,
            forward_hidden: w,
            backward_hidden: w,
            actor_hidden: w,
        },
        batch_size: n,
        ..FbConfig::default()
    }
}

/// A `[r, c]` tensor's rows, in f64.
pub fn rows<B: burn::prelude::Backend>(t: burn::prelude::Tensor<B, 2>) -> Vec<Vec<f64>> {
    let [r, c] = t.dims();
    let v = t.into_data().convert::<f32>().into_vec::<f32>().unwrap();
    (0..r)
        .map(|i| v[i * c..(i + 1) * c].iter().map(|&x| x as f64).collect())
        .collect()
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The FB losses of algorithms §2.3–§2.4 written out with loops.
pub struct DirectLosses {
    /// `Σ_k [½ mean_{i≠j} (M_k - γ_i M̄)² - mean_i M_k[i, i]]`, and its two parts summed over the heads.
    pub fb: f64,
    pub diag: f64,
    pub offdiag: f64,
    /// `mean_{i≠j} C² - 2 mean_i C[i, i]` with `C = B' B'ᵀ`.
    pub ortho: f64,
}

/// [`DirectLosses`] from the rows of the online heads `f` at (s, a), the online B at the next goals `bn`,
/// the target heads `tf1`, `tf2` at (s', a'), the target B `tb`, and each row's discount `gamma`.
pub fn direct_losses(
    f: [&[Vec<f64>]; 2],
    bn: &[Vec<f64>],
    (tf1, tf2): (&[Vec<f64>], &[Vec<f64>]),
    tb: &[Vec<f64>],
    gamma: &[f64],
) -> DirectLosses {
    let n = bn.len();
    let pairs = (n * (n - 1)) as f64;
    let mut out = DirectLosses {
        fb: 0.0,
        diag: 0.0,
        offdiag: 0.0,
        ortho: 0.0,
    };
    for f in f {
        let (mut off, mut diag) = (0.0, 0.0);
        for i in 0..n {
            for j in 0..n {
                let mij = dot(&f[i], &bn[j]);
                if i == j {
                    diag += mij;
                } else {
                    let target = dot(&tf1[i], &tb[j]).min(dot(&tf2[i], &tb[j]));
                    off += (mij - gamma[i] * target).powi(2);
                }
            }
        }
        let (off, diag) = (0.5 * off / pairs, diag / n as f64);
        out.fb += off - diag;
        out.offdiag += off;
        out.diag += diag;
    }
    let (mut c_off, mut c_diag) = (0.0, 0.0);
    for i in 0..n {
        for j in 0..n {
            let c = dot(&bn[i], &bn[j]);
            if i == j { c_diag += c } else { c_off += c * c }
        }
    }
    out.ortho = c_off / pairs - 2.0 * c_diag / n as f64;
    out
}

/// This process's resident memory (kB).
pub fn rss_kb() -> usize {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))
        .unwrap()
        .split_whitespace()
        .nth(1)
        .unwrap()
        .parse()
        .unwrap()
}

/// A CSV's lines without their last column (the timing `steps_per_s` in train.csv).
pub fn strip(p: &Path) -> Vec<String> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').map_or(l, |x| x.0).to_string())
        .collect()
}

/// A tiny config whose dataset lives in `dir`.
pub fn tiny_config(dir: &Path, steps: u64, every: u64) -> String {
    format!(
        r#"
[run]
method = "fb"
seed = 3
steps = {steps}
log_every = 5

[env]
domain = "cheetah"
occlusion_f = "flickering:0.2"
occlusion_b = "noisy:0.1"

[[data.datasets]]
path = "{}"
collect = {{ agent = "random", episodes = 2, seed = 1 }}

[agent]
batch_size = 32

[agent.archi]
z_dim = 8
preprocessor_dim = 32
forward_hidden = 32
backward_hidden = 32
actor_hidden = 32

[eval]
every = {every}
episodes = 1
labels = 200
tasks = ["cheetah_run"]
"#,
        dir.join("data.parquet").display()
    )
}

/// Copies a folder and everything under it.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// Trains the 40-step config `cfg` uninterrupted into `dir/a`, and into `dir/b` for 30 steps; then, as after
/// a crash past step 20, replaces b's latest checkpoint with step_20 and resumes b to step 40. Asserts that the
/// CSVs were truncated to step 20 and continued: identical rows (bar the timing column). Returns (a, b).
pub fn interrupted_and_whole_runs(cfg: &Path, dir: &Path) -> (PathBuf, PathBuf) {
    let a = dir.join("a");
    train(cfg, &a, &[]);
    let b = dir.join("b");
    train(cfg, &b, &["run.steps=30"]);
    let latest = b.join("checkpoints/latest");
    std::fs::remove_dir_all(&latest).unwrap();
    copy_dir(&b.join("checkpoints/step_20"), &latest);
    ok(&fbm(&[
        "train",
        "--resume",
        b.to_str().unwrap(),
        "--set",
        "run.steps=40",
    ]));
    assert_eq!(strip(&a.join("train.csv")), strip(&b.join("train.csv")));
    assert_eq!(
        std::fs::read_to_string(a.join("eval.csv")).unwrap(),
        std::fs::read_to_string(b.join("eval.csv")).unwrap()
    );
    (a, b)
}

/// FB-M with a memory model end to end: `fbm train` of [`tiny_config`] (20 steps, evaluations at 0, 10 and
/// 20) with `set` on ndarray, finite training logs, `fbm eval` of the checkpoint; then `--backend fused`:
/// with `refused = Some(model)` (a memory only Burn's backends have) refused with one sentence naming
/// `model` and nothing written, with `None` trained there too (finite logs, three evaluations). Returns the
/// test's folder and the `train` arguments (without `--backend` and `--out`).
pub fn memory_end_to_end(
    name: &str,
    set: &[&str],
    refused: Option<&str>,
) -> (PathBuf, Vec<String>) {
    let dir = tmpdir(name);
    let cfg = dir.join("tiny.toml");
    std::fs::write(&cfg, tiny_config(&dir, 20, 10)).unwrap();
    let mut args: Vec<String> = vec!["train".into(), "--config".into(), cfg.display().to_string()];
    for s in set {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    let with = |extra: &[&str]| -> Vec<String> {
        let mut a = args.clone();
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let run_args = |a: &[String]| fbm(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let run = dir.join("run");
    ok(&run_args(&with(&[
        "--backend",
        "ndarray",
        "--out",
        run.to_str().unwrap(),
    ])));
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    assert_eq!(
        eval.lines().count(),
        1 + 3,
        "evaluations at steps 0, 10 and 20:\n{eval}"
    );
    let trained = std::fs::read_to_string(run.join("train.csv")).unwrap();
    assert!(trained.lines().skip(1).all(|l| {
        l.split(',')
            .all(|x| x.parse::<f64>().is_ok_and(f64::is_finite))
    }));
    let checkpoint = run.to_str().unwrap();
    ok(&fbm(&[
        "eval",
        "--checkpoint",
        checkpoint,
        "--episodes",
        "1",
        "--labels",
        "100",
    ]));

    let fused = dir.join("fused");
    let o = run_args(&with(&[
        "--backend",
        "fused",
        "--out",
        fused.to_str().unwrap(),
    ]));
    let Some(model) = refused else {
        ok(&o);
        let trained = std::fs::read_to_string(fused.join("train.csv")).unwrap();
        assert!(trained.lines().skip(1).all(|l| {
            l.split(',')
                .all(|x| x.parse::<f64>().is_ok_and(f64::is_finite))
        }));
        let eval = std::fs::read_to_string(fused.join("eval.csv")).unwrap();
        assert_eq!(eval.lines().count(), 1 + 3, "fused evaluations:\n{eval}");
        return (dir, args);
    };
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains(&format!("the fused engine has no {model} memory")) && e.lines().count() == 1,
        "{e}"
    );
    assert!(!fused.exists(), "nothing written for a refused run");
    (dir, args)
}

/// A tensor from row-major CPU data on the default device.
pub fn t<B: burn::prelude::Backend, const D: usize>(
    v: &[f32],
    shape: [usize; D],
) -> burn::prelude::Tensor<B, D> {
    let data = burn::tensor::TensorData::new(v.to_vec(), shape);
    burn::prelude::Tensor::from_data(data, &Default::default())
}

/// A tensor's values, row-major.
pub fn vals<B: burn::prelude::Backend, const D: usize>(x: burn::prelude::Tensor<B, D>) -> Vec<f32> {
    x.into_data().convert::<f32>().into_vec().unwrap()
}

/// Every parameter gradient of a module in visit order (the fused engine's buffer layout), zeros where a
/// parameter got none.
pub fn param_grads<M: burn::module::Module<AutodiffNd>>(
    m: &M,
    grads: &<AutodiffNd as burn::tensor::backend::AutodiffBackend>::Gradients,
) -> Vec<f32> {
    struct Grads<'a>(
        &'a <AutodiffNd as burn::tensor::backend::AutodiffBackend>::Gradients,
        Vec<f32>,
    );
    impl burn::module::ModuleVisitor<AutodiffNd> for Grads<'_> {
        fn visit_float<const D: usize>(
            &mut self,
            p: &burn::module::Param<burn::prelude::Tensor<AutodiffNd, D>>,
        ) {
            let g = p.grad(self.0).unwrap_or_else(|| {
                burn::prelude::Tensor::zeros(p.val().shape(), &Default::default())
            });
            self.1.extend(vals(g));
        }
    }
    let mut v = Grads(grads, Vec::new());
    m.visit(&mut v);
    v.1
}

/// Burn's autodiff on ndarray, the backend the engine checks run on.
pub type AutodiffNd = burn::backend::Autodiff<burn::backend::NdArray>;

/// `n` uniform draws in [-1, 1).
pub fn random(n: usize, rng: &mut rand::rngs::StdRng) -> Vec<f32> {
    use rand::Rng;
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Element-wise closeness, relative to the larger of |b| and 1.
pub fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * y.abs().max(1.0),
            "{what}[{k}]: {x} vs {y}"
        );
    }
}

/// A hand-written engine's parameter gradients `g` against Burn's autodiff `burn_g` ([`assert_close`] at
/// 1e-4), printing the worst difference under `what`.
pub fn assert_grads_close(g: &[f32], burn_g: &[f32], what: &str) {
    let worst = g
        .iter()
        .zip(burn_g)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("{what}: worst parameter gradient difference {worst:.2e}");
    assert_close(g, burn_g, 1e-4, &format!("{what}: parameter gradients"));
}

/// The last `s` columns of each row of `x` (rows of `width`), written out here: the newest step's part of
/// a window's gradient.
pub fn last_cols(x: &[f32], width: usize, s: usize) -> Vec<f32> {
    x.chunks_exact(width)
        .flat_map(|r| r[width - s..].to_vec())
        .collect()
}

/// The index and size of the largest element-wise difference of two equally long vectors.
pub fn worst_difference(a: &[f32], b: &[f32]) -> (usize, f32) {
    assert_eq!(a.len(), b.len(), "vectors of different lengths");
    (0..a.len())
        .map(|i| (i, (a[i] - b[i]).abs()))
        .fold((0, 0.0f32), |w, x| if x.1 > w.1 { x } else { w })
}

/// Each named `(name, burn, fused)` value pair of one step equal within 2e-4 relative (absolute below 1): the
/// engines' metrics after the same update.
pub fn close_metric_pairs(ctx: &str, pairs: &[(&str, f32, f32)]) {
    for &(name, x, y) in pairs {
        assert!(
            (x - y).abs() <= 2e-4 * x.abs().max(1.0),
            "{ctx} {name}: burn {x} vs fused {y}"
        );
    }
}
