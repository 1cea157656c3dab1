//! Kernels of the fused engine: the matrix product, tanh, and row/column copies.

use gemm::{Parallelism, gemm};

/// Rows per rayon task in the element-wise passes (both cores on the paper's batch, one task on tiny ones).
pub const ROWS: usize = 64;

/// How a [`matmul`] operand is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// As the product reads it: `a` is `[m, k]`, `b` is `[k, n]`.
    AsIs,
    /// Transposed: `a` is stored `[k, m]`, `b` `[n, k]`.
    Transposed,
}

/// What a [`matmul`] does with `c`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Write {
    Overwrite,
    /// Adds the product to `c`.
    Accumulate,
}

/// A matrix product's shape and operands: `c [m, n] (+)= op(a) [m, k] · op(b) [k, n]`, all row-major.
/// Built as `Product::new(m, k, n)`, then `.a_t()` / `.b_t()` for a transposed operand and `.add()` to
/// accumulate: `Product::new(n, n, d).a_t().add()` is `c += aᵀ b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Product {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub a: Layout,
    pub b: Layout,
    pub write: Write,
}

impl Product {
    /// `c = a · b` with `a [m, k]`, `b [k, n]`.
    pub const fn new(m: usize, k: usize, n: usize) -> Product {
        Product {
            m,
            k,
            n,
            a: Layout::AsIs,
            b: Layout::AsIs,
            write: Write::Overwrite,
        }
    }
    /// `a` stored transposed (`[k, m]`).
    pub const fn a_t(self) -> Product {
        Product {
            a: Layout::Transposed,
            ..self
        }
    }
    /// `b` stored transposed (`[n, k]`).
    pub const fn b_t(self) -> Product {
        Product {
            b: Layout::Transposed,
            ..self
        }
    }
    /// Add the product to `c` instead of overwriting it.
    pub const fn add(self) -> Product {
        Product {
            write: Write::Accumulate,
            ..self
        }
    }
}

/// `c (+)= op(a) · op(b)` as `p` says, on rayon's threads.
pub fn matmul(c: &mut [f32], a: &[f32], b: &[f32], p: Product) {
    matmul_with(c, a, b, p, Parallelism::Rayon(0))
}

/// [`matmul`] on the calling thread alone: for callers that already run one task per thread (the GRU's
/// recursion over a part of the batch).
pub fn matmul_serial(c: &mut [f32], a: &[f32], b: &[f32], p: Product) {
    matmul_with(c, a, b, p, Parallelism::None)
}

fn matmul_with(c: &mut [f32], a: &[f32], b: &[f32], p: Product, parallelism: Parallelism) {
    let Product { m, k, n, .. } = p;
    let acc = p.write == Write::Accumulate;
    assert!(
        c.len() == m * n && a.len() == m * k && b.len() == k * n,
        "matmul shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c.fill(0.0);
        }
        return;
    }
    let (a_rs, a_cs) = match p.a {
        Layout::Transposed => (1, m as isize),
        Layout::AsIs => (k as isize, 1),
    };
    let (b_rs, b_cs) = match p.b {
        Layout::Transposed => (1, k as isize),
        Layout::AsIs => (n as isize, 1),
    };
    // SAFETY: the slices hold exactly the strided extents above (checked lengths), and `c` does not alias.
    unsafe {
        gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// tanh as a rational function of odd degree 13 over even degree 6 (the classic minimax form used by Eigen
/// and XNNPACK), clamped where tanh rounds to ±1 in f32; `tests/fused.rs` bounds its error against f64 tanh.
/// libm's `tanhf` was 15% of the step (about 3.4M calls per step at the paper's sizes); this vectorises.
#[inline]
pub fn fast_tanh(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = p * x2 + -8.604_672e-11;
    let p = p * x2 + 5.122_297e-8;
    let p = p * x2 + 1.485_722_4e-5;
    let p = p * x2 + 6.372_619_3e-4;
    let p = (p * x2 + 4.893_524_6e-3) * x;
    let q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    let q = q * x2 + 2.268_434_6e-3;
    let q = q * x2 + 4.893_525e-3;
    if x.abs() < 4e-4 { x } else { p / q }
}

/// Columns `from..from + w` of a `[n, cols]` matrix.
pub fn cols(x: &[f32], cols: usize, from: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(x.len() / cols * w);
    for r in x.chunks_exact(cols) {
        out.extend_from_slice(&r[from..from + w]);
    }
    out
}

/// Row-wise concatenation `[n, a] ++ [n, b] -> [n, a + b]`.
pub fn concat_rows(x: &[f32], a: usize, y: &[f32], b: usize) -> Vec<f32> {
    let n = x.len() / a;
    assert_eq!(y.len(), n * b, "rows differ");
    let mut out = Vec::with_capacity(n * (a + b));
    for (u, v) in x.chunks_exact(a).zip(y.chunks_exact(b)) {
        out.extend_from_slice(u);
        out.extend_from_slice(v);
    }
    out
}

/// `a += b` element-wise.
pub fn add_into(a: &mut [f32], b: &[f32]) {
    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
}
