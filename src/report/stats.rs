//! rliable's statistics: the interquartile mean, stratified bootstrap confidence
//! intervals with percentile intervals and numpy's linear interpolation, and the probability of improvement.
//!
//! Scores come as *strata*: one column per task (or (domain, setting, task) cell), each holding that column's
//! runs. Columns may hold different numbers of runs.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;

/// scipy's `trim_mean(v, 0.25)`: sort, cut `floor(0.25 n)` from each end, mean of the rest. For n < 4 the cut
/// is 0 (the plain mean).
pub fn iqm(v: &[f64]) -> f64 {
    assert!(!v.is_empty(), "IQM of an empty set");
    let mut s = v.to_vec();
    s.sort_unstable_by(f64::total_cmp);
    iqm_sorted(&s)
}

fn iqm_sorted(s: &[f64]) -> f64 {
    let cut = s.len() / 4;
    let kept = &s[cut..s.len() - cut];
    kept.iter().sum::<f64>() / kept.len() as f64
}

/// IQM over every value of every column (rliable's `aggregate_iqm`, `axis=None`).
pub fn aggregate_iqm(columns: &[Vec<f64>]) -> f64 {
    let flat: Vec<f64> = columns.iter().flatten().copied().collect();
    iqm(&flat)
}

pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// The all-task score of one evaluation: the mean over tasks of each task's IQM over its episodes.
pub fn all_task_score<'a>(per_task: impl IntoIterator<Item = &'a [f64]>) -> f64 {
    let iqms: Vec<f64> = per_task.into_iter().map(iqm).collect();
    mean(&iqms)
}

/// Population standard deviation (numpy's default `ddof = 0`).
pub fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt()
}

/// numpy's `percentile(v, p)` with the default linear interpolation, on sorted `v`.
pub fn percentile_linear(sorted: &[f64], p: f64) -> f64 {
    assert!(!sorted.is_empty());
    let h = (sorted.len() - 1) as f64 * p / 100.0;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// A point estimate with its bootstrap interval and what produced it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub point: f64,
    pub low: f64,
    pub high: f64,
}

/// Settings of a bootstrap, recorded in every report.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Bootstrap {
    pub reps: usize,
    /// Interval size, e.g. 0.95.
    pub ci: f64,
    pub seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Bootstrap {
            reps: 50_000,
            ci: 0.95,
            seed: 0,
        }
    }
}

/// The random stream of replicate `r`: derived from `(seed, r)` alone, so results do not depend on the
/// thread count.
fn replicate_rng(seed: u64, r: usize) -> StdRng {
    StdRng::seed_from_u64(
        seed ^ (r as u64)
            .wrapping_add(1)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15),
    )
}

fn interval(point: f64, mut boot: Vec<f64>, ci: f64) -> Interval {
    boot.sort_unstable_by(f64::total_cmp);
    let alpha = 100.0 * (1.0 - ci) / 2.0;
    Interval {
        point,
        low: percentile_linear(&boot, alpha),
        high: percentile_linear(&boot, 100.0 - alpha),
    }
}

/// Stratified bootstrap of the aggregate IQM: each replicate resamples, within every column, as many runs as
/// the column holds, with replacement (rliable's `StratifiedBootstrap`, `task_bootstrap = False`).
pub fn iqm_ci(columns: &[Vec<f64>], b: Bootstrap) -> Interval {
    assert!(
        columns.iter().all(|c| !c.is_empty()),
        "a stratum without runs"
    );
    let total: usize = columns.iter().map(Vec::len).sum();
    let boot: Vec<f64> = (0..b.reps)
        .into_par_iter()
        .map_init(
            || Vec::with_capacity(total),
            |buf, r| {
                let mut rng = replicate_rng(b.seed, r);
                buf.clear();
                for c in columns {
                    for _ in 0..c.len() {
                        buf.push(c[rng.random_range(0..c.len())]);
                    }
                }
                buf.sort_unstable_by(f64::total_cmp);
                iqm_sorted(buf)
            },
        )
        .collect();
    interval(aggregate_iqm(columns), boot, b.ci)
}

/// Mann–Whitney U of `x > y` over `n_x n_y` (ties count ½).
fn prob_greater(x: &[f64], y: &[f64]) -> f64 {
    let mut u = 0.0;
    for a in x {
        for c in y {
            u += if a > c {
                1.0
            } else if a == c {
                0.5
            } else {
                0.0
            };
        }
    }
    u / (x.len() * y.len()) as f64
}

/// rliable's `probability_of_improvement(x, y)`: the per-column P(X > Y), averaged over columns. `x[m]` and
/// `y[m]` are the runs of the two methods on column m.
pub fn probability_of_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    assert_eq!(x.len(), y.len(), "the two methods need the same columns");
    x.iter()
        .zip(y)
        .map(|(a, b)| prob_greater(a, b))
        .sum::<f64>()
        / x.len() as f64
}

/// Probability of improvement with a `StratifiedIndependentBootstrap` interval: both methods' columns are
/// resampled independently.
pub fn probability_of_improvement_ci(x: &[Vec<f64>], y: &[Vec<f64>], b: Bootstrap) -> Interval {
    let boot: Vec<f64> = (0..b.reps)
        .into_par_iter()
        .map(|r| {
            let mut rng = replicate_rng(b.seed, r);
            let mut resample = |cols: &[Vec<f64>]| -> Vec<Vec<f64>> {
                cols.iter()
                    .map(|c| {
                        (0..c.len())
                            .map(|_| c[rng.random_range(0..c.len())])
                            .collect()
                    })
                    .collect()
            };
            let (xs, ys) = (resample(x), resample(y));
            probability_of_improvement(&xs, &ys)
        })
        .collect();
    interval(probability_of_improvement(x, y), boot, b.ci)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// rliable's fixtures (`tests/rliable/metrics_test.py`), as `[runs][tasks]`, turned into columns.
    fn columns(runs: &[[f64; 2]]) -> Vec<Vec<f64>> {
        (0..2)
            .map(|m| runs.iter().map(|r| r[m]).collect())
            .collect()
    }

    #[test]
    fn rliable_fixtures() {
        let x = columns(&[[1., 2.], [2., 2.], [1., 1.], [2., 1.]]);
        let y = columns(&[[1., 1.], [2., 2.], [3., 3.]]);
        assert_eq!(aggregate_iqm(&x), 1.5);
        assert_eq!(aggregate_iqm(&y), 2.0);
        assert!((probability_of_improvement(&x, &y) - 1.0 / 3.0).abs() < 1e-15);
        // identical inputs give 0.5
        assert_eq!(probability_of_improvement(&x, &x), 0.5);
    }

    #[test]
    fn iqm_follows_scipy_truncation() {
        assert_eq!(iqm(&[3.0]), 3.0);
        assert_eq!(iqm(&[1.0, 2.0, 10.0]), 13.0 / 3.0); // n < 4: plain mean
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 100.0]), 2.5); // cut 1 each side
        assert_eq!(iqm(&[5.0, 1.0, 2.0, 3.0, 4.0, 100.0, -50.0]), 3.0); // n = 7: cut 1
        assert_eq!(iqm(&(1..=9).map(f64::from).collect::<Vec<_>>()), 5.0); // n = 9: cut 2 → 3..7
    }

    #[test]
    fn percentile_matches_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0, 10.0];
        // numpy.percentile(v, [0, 2.5, 50, 97.5, 100]) = [1.0, 1.1, 3.0, 9.4, 10.0]
        for (p, want) in [
            (0.0, 1.0),
            (2.5, 1.1),
            (50.0, 3.0),
            (97.5, 9.4),
            (100.0, 10.0),
        ] {
            assert!((percentile_linear(&v, p) - want).abs() < 1e-12, "p{p}");
        }
    }

    #[test]
    fn bootstrap_properties() {
        let b = Bootstrap {
            reps: 5_000,
            ci: 0.95,
            seed: 3,
        };
        let mut rng = StdRng::seed_from_u64(1);
        let cols: Vec<Vec<f64>> = (0..6)
            .map(|_| (0..5).map(|_| rng.random::<f64>()).collect())
            .collect();
        let i = iqm_ci(&cols, b);
        assert!(i.low <= i.point && i.point <= i.high, "{i:?}");
        assert!(i.high > i.low);
        // equal runs: zero width
        let flat = vec![vec![0.7; 5]; 6];
        let z = iqm_ci(&flat, b);
        assert_eq!(z.low, z.high, "zero width");
        assert_eq!(z.low, z.point);
        assert!((z.point - 0.7).abs() < 1e-12);
        // more runs from the same distribution: a narrower interval
        let many: Vec<Vec<f64>> = (0..6)
            .map(|_| (0..50).map(|_| rng.random::<f64>()).collect())
            .collect();
        let w = iqm_ci(&many, b);
        assert!(w.high - w.low < 0.6 * (i.high - i.low), "{w:?} vs {i:?}");
        // independent of the thread count
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert_eq!(pool.install(|| iqm_ci(&cols, b)), i);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        assert_eq!(pool.install(|| iqm_ci(&cols, b)), i);
        // probability of improvement: the interval holds the point, and a clear winner is near 1
        let better: Vec<Vec<f64>> = cols
            .iter()
            .map(|c| c.iter().map(|x| x + 2.0).collect())
            .collect();
        let p = probability_of_improvement_ci(&better, &cols, Bootstrap { reps: 2000, ..b });
        assert_eq!(p.point, 1.0);
        assert_eq!((p.low, p.high), (1.0, 1.0));
        let q = probability_of_improvement_ci(
            &cols,
            &many[..6].to_vec(),
            Bootstrap { reps: 2000, ..b },
        );
        assert!(q.low <= q.point && q.point <= q.high);
    }
}
