//! Small dense linear algebra on the CPU in float64 (d × d with d ≈ 50): the symmetric eigen-decomposition
//! (Householder tridiagonalisation and QL), the Moore–Penrose pseudo-inverse of a symmetric matrix, and least
//! squares through it. HILP uses them for its z sampling (the pseudo-inverse of φ's covariance, algorithms §4.5) and its task
//! inference (`torch.linalg.lstsq`, algorithms §4.7).

/// Eigenvalues and eigenvectors of a symmetric `a [n·n]` (row-major): `(values [n], vectors [n·n])` with
/// eigenvector k in column k. Householder reduction to tridiagonal form, then the implicit QL iteration with
/// shifts (the EISPACK `tred2` / `tql2` pair): O(n³), about 10 n³ flops.
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(a.len(), n * n);
    if n == 0 {
        return (Vec::new(), Vec::new());
    }
    let mut v = a.to_vec();
    let (mut d, mut e) = (vec![0.0; n], vec![0.0; n]);
    tridiagonalize(&mut v, &mut d, &mut e, n);
    tridiagonal_ql(&mut v, &mut d, &mut e, n);
    (d, v)
}

/// Householder reduction of the symmetric matrix in `v` to tridiagonal form: diagonal `d`, sub-diagonal
/// `e[1..]`, and the accumulated orthogonal transformation left in `v`.
fn tridiagonalize(v: &mut [f64], d: &mut [f64], e: &mut [f64], n: usize) {
    let at = |i: usize, j: usize| i * n + j;
    for j in 0..n {
        d[j] = v[at(n - 1, j)];
    }
    for i in (1..n).rev() {
        let scale: f64 = d[..i].iter().map(|x| x.abs()).sum();
        let mut h = 0.0;
        if scale == 0.0 {
            e[i] = d[i - 1];
            for j in 0..i {
                d[j] = v[at(i - 1, j)];
                v[at(i, j)] = 0.0;
                v[at(j, i)] = 0.0;
            }
        } else {
            // the Householder vector
            for x in d[..i].iter_mut() {
                *x /= scale;
                h += *x * *x;
            }
            let f = d[i - 1];
            let g = if f > 0.0 { -h.sqrt() } else { h.sqrt() };
            e[i] = scale * g;
            h -= f * g;
            d[i - 1] = f - g;
            e[..i].iter_mut().for_each(|x| *x = 0.0);
            // the similarity transformation of the remaining columns
            for j in 0..i {
                let f = d[j];
                v[at(j, i)] = f;
                let mut g = e[j] + v[at(j, j)] * f;
                for k in j + 1..i {
                    g += v[at(k, j)] * d[k];
                    e[k] += v[at(k, j)] * f;
                }
                e[j] = g;
            }
            let mut f = 0.0;
            for j in 0..i {
                e[j] /= h;
                f += e[j] * d[j];
            }
            let hh = f / (h + h);
            for j in 0..i {
                e[j] -= hh * d[j];
            }
            for j in 0..i {
                let (f, g) = (d[j], e[j]);
                for k in j..i {
                    v[at(k, j)] -= f * e[k] + g * d[k];
                }
                d[j] = v[at(i - 1, j)];
                v[at(i, j)] = 0.0;
            }
        }
        d[i] = h;
    }
    // accumulate the transformations
    for i in 0..n - 1 {
        v[at(n - 1, i)] = v[at(i, i)];
        v[at(i, i)] = 1.0;
        let h = d[i + 1];
        if h != 0.0 {
            for k in 0..=i {
                d[k] = v[at(k, i + 1)] / h;
            }
            for j in 0..=i {
                let g: f64 = (0..=i).map(|k| v[at(k, i + 1)] * v[at(k, j)]).sum();
                for k in 0..=i {
                    v[at(k, j)] -= g * d[k];
                }
            }
        }
        for k in 0..=i {
            v[at(k, i + 1)] = 0.0;
        }
    }
    for j in 0..n {
        d[j] = v[at(n - 1, j)];
        v[at(n - 1, j)] = 0.0;
    }
    v[at(n - 1, n - 1)] = 1.0;
    e[0] = 0.0;
}

/// The implicit QL iteration on the tridiagonal matrix `(d, e)`, rotating `v`'s columns along: `d` ends as
/// the eigenvalues, `v`'s columns as the eigenvectors.
fn tridiagonal_ql(v: &mut [f64], d: &mut [f64], e: &mut [f64], n: usize) {
    let at = |i: usize, j: usize| i * n + j;
    for i in 1..n {
        e[i - 1] = e[i];
    }
    e[n - 1] = 0.0;
    let (mut f, mut tst1) = (0.0f64, 0.0f64);
    let eps = f64::EPSILON;
    for l in 0..n {
        // the first negligible sub-diagonal element at or after l
        tst1 = tst1.max(d[l].abs() + e[l].abs());
        let mut m = l;
        while m < n - 1 && e[m].abs() > eps * tst1 {
            m += 1;
        }
        if m > l {
            for _iteration in 0..100 {
                // the implicit shift
                let g = d[l];
                let mut p = (d[l + 1] - g) / (2.0 * e[l]);
                let mut r = p.hypot(1.0);
                if p < 0.0 {
                    r = -r;
                }
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                let dl1 = d[l + 1];
                let h = g - d[l];
                for x in d[l + 2..].iter_mut() {
                    *x -= h;
                }
                f += h;
                // the QL transformation
                p = d[m];
                let (mut c, mut c2, mut c3) = (1.0, 1.0, 1.0);
                let el1 = e[l + 1];
                let (mut s, mut s2) = (0.0, 0.0);
                for i in (l..m).rev() {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    let g = c * e[i];
                    let h = c * p;
                    r = p.hypot(e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    for k in 0..n {
                        let h = v[at(k, i + 1)];
                        v[at(k, i + 1)] = s * v[at(k, i)] + c * h;
                        v[at(k, i)] = c * v[at(k, i)] - s * h;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
                if e[l].abs() <= eps * tst1 {
                    break;
                }
            }
        }
        d[l] += f;
        e[l] = 0.0;
    }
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

/// `normalize_sqrt_d` of one float64 row, as float32: `√d · w / max(‖w‖, 1e-12)` (HILP's z, a random z).
pub fn to_sqrt_d(w: &[f64]) -> Vec<f32> {
    let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    let sqrt_d = (w.len() as f64).sqrt();
    w.iter().map(|v| (v * sqrt_d / norm) as f32).collect()
}

/// A `rows × cols` (row-major) matrix with orthonormal rows or columns, whichever are fewer, distributed as
/// PyTorch's `nn.init.orthogonal_` makes it: the Q factor of a Gaussian matrix (transposed first when wide)
/// with R's diagonal made positive, here by modified Gram–Schmidt in float64 (whose R diagonal is positive
/// already). `gaussian` supplies the standard normal draws, row-major over `[rows, cols]`.
pub fn orthogonal(rows: usize, cols: usize, mut gaussian: impl FnMut() -> f64) -> Vec<f64> {
    let a: Vec<f64> = (0..rows * cols).map(|_| gaussian()).collect();
    // the tall orientation [m, k], m ≥ k, held as k columns of length m
    let (m, k) = (rows.max(cols), rows.min(cols));
    let mut q: Vec<Vec<f64>> = (0..k)
        .map(|j| {
            (0..m)
                .map(|i| {
                    if rows >= cols {
                        a[i * cols + j]
                    } else {
                        a[j * cols + i]
                    }
                })
                .collect()
        })
        .collect();
    for j in 0..k {
        let (done, rest) = q.split_at_mut(j);
        let v = &mut rest[0];
        for qi in done.iter() {
            let r: f64 = qi.iter().zip(v.iter()).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(qi).for_each(|(x, y)| *x -= r * y);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
    }
    let mut out = vec![0.0; rows * cols];
    for (j, col) in q.iter().enumerate() {
        for (i, x) in col.iter().enumerate() {
            if rows >= cols {
                out[i * cols + j] = *x;
            } else {
                out[j * cols + i] = *x;
            }
        }
    }
    out
}
