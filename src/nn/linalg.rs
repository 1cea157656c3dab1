//! Small dense linear algebra on the CPU in float64 (d × d with d ≈ 50): the symmetric eigen-decomposition
//! (cyclic Jacobi), the Moore–Penrose pseudo-inverse of a symmetric matrix, and least squares through it.
//! HILP uses them for its z sampling (the pseudo-inverse of φ's covariance, algorithms §4.5) and its task
//! inference (`torch.linalg.lstsq`, §4.7).

/// Eigenvalues and eigenvectors of a symmetric `a [n·n]` (row-major): `(values [n], vectors [n·n])` with
/// eigenvector k in column k. Cyclic Jacobi rotations until the off-diagonal mass is negligible.
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(a.len(), n * n);
    let mut m = a.to_vec();
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let total: f64 = m.iter().map(|x| x * x).sum::<f64>().max(f64::MIN_POSITIVE);
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i * n + j] * m[i * n + j])
            .sum();
        if off <= 1e-30 * total {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[p * n + q];
                if apq.abs() <= 1e-300 {
                    continue;
                }
                let theta = (m[q * n + q] - m[p * n + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // m ← Jᵀ m J on rows and columns p, q
                for k in 0..n {
                    let (mkp, mkq) = (m[k * n + p], m[k * n + q]);
                    m[k * n + p] = c * mkp - s * mkq;
                    m[k * n + q] = s * mkp + c * mkq;
                }
                for k in 0..n {
                    let (mpk, mqk) = (m[p * n + k], m[q * n + k]);
                    m[p * n + k] = c * mpk - s * mqk;
                    m[q * n + k] = s * mpk + c * mqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| m[i * n + i]).collect(), v)
}

/// The pseudo-inverse of a symmetric `a [n·n]`: eigenvalues below `n · ε_f32 · max|λ|` (the cut-off
/// `torch.linalg.pinv` applies to float32 inputs) count as zero.
pub fn pinv_symmetric(a: &[f64], n: usize) -> Vec<f64> {
    let (values, vectors) = symmetric_eigen(a, n);
    let max = values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let cutoff = n as f64 * f32::EPSILON as f64 * max;
    let mut out = vec![0.0; n * n];
    for (k, &lam) in values.iter().enumerate() {
        if lam.abs() <= cutoff || lam == 0.0 {
            continue;
        }
        for i in 0..n {
            let vi = vectors[i * n + k] / lam;
            if vi == 0.0 {
                continue;
            }
            for j in 0..n {
                out[i * n + j] += vi * vectors[j * n + k];
            }
        }
    }
    out
}

/// `xᵀx [d·d]` of row-major `x [m·d]`, in float64.
pub fn gram(x: &[f32], d: usize) -> Vec<f64> {
    let mut g = vec![0.0; d * d];
    for row in x.chunks_exact(d) {
        for i in 0..d {
            let ri = row[i] as f64;
            for j in i..d {
                g[i * d + j] += ri * row[j] as f64;
            }
        }
    }
    for i in 0..d {
        for j in 0..i {
            g[i * d + j] = g[j * d + i];
        }
    }
    g
}

/// The minimum-norm least-squares solution of `x w ≈ y` for `x [m·d]`, `y [m]`: `w = (xᵀx)⁺ xᵀy`.
pub fn least_squares(x: &[f32], y: &[f32], d: usize) -> Vec<f64> {
    assert_eq!(x.len(), y.len() * d);
    let pinv = pinv_symmetric(&gram(x, d), d);
    let mut xty = vec![0.0f64; d];
    for (row, &t) in x.chunks_exact(d).zip(y) {
        for (a, &v) in xty.iter_mut().zip(row) {
            *a += v as f64 * t as f64;
        }
    }
    (0..d)
        .map(|i| (0..d).map(|j| pinv[i * d + j] * xty[j]).sum())
        .collect()
}
