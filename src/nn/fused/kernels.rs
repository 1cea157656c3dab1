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
    if dots_in_fixed_order(c, a, b, p, acc) {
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

/// `$name` = `$generic` compiled for AVX-512, or AVX2 + FMA, where the CPU has them, else as built (the build
/// targets baseline x86-64, where `mul_add` is a call to libm's `fmaf`). The GRU's gate loops (7.5 ns per
/// element as built, 3.0 on AVX-512) and the fixed-order dot products below use it.
macro_rules! multiversion {
    ($name:ident => $generic:ident ($($arg:ident: $ty:ty),*) $(-> $ret:ty)?) => {
        fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features `avx512` is compiled for
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above
                    return unsafe { avx2($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

pub(crate) use multiversion;

// `dots_in_fixed_order`: `dots_in_fixed_order_as_built` compiled for the CPU's vector features.
multiversion!(dots_in_fixed_order => dots_in_fixed_order_as_built(
    c: &mut [f32], a: &[f32], b: &[f32], p: Product, acc: bool
) -> bool);

/// The products gemm computes as dot products, computed here in the order of gemm's 256-bit (AVX2 + FMA)
/// code, so that their bits do not depend on the CPU. gemm 0.19 sums a dot product in as many lanes as the
/// CPU's vectors hold: eight without AVX-512, sixteen with it, and the two round differently (fbm's RND
/// collections, whose critic ends in a product with one output column, differed by machine before this:
/// `docs/testing.md`, "Bits that do not depend on the CPU"). Its other products sum each output along k in
/// one fused multiply-add chain whatever the vector width, so they are left to it. gemm (after turning a
/// product with more than one column around so that its output is column-major) takes
/// - its horizontal kernel ([`hdot_v3`]) when the left operand's rows and the right one's columns are
///   contiguous and the output has at most 256 entries: here `c [m, 1] = a [m, k] · b` with m ≤ 256 (or
///   m = 1), and `c [m, n] = a [m, k] · bᵀ` with b stored `[n, k]` and m·n ≤ 256 (a stored as is, or m = 1);
/// - otherwise, for k > 2, its row-major matrix-vector product ([`dot_v3`]): `c [m, 1] = a [m, k] · b` with
///   m > 256, and `c [1, n] = a · bᵀ` with n > 256.
///
/// Returns whether `p` was one of them (and `c` written). Compiled for the CPU's vector features
/// ([`multiversion`]), so that `mul_add` is one instruction rather than a call to libm's `fmaf`; the lanes are
/// written out in the code and floating-point operations are never reassociated, so the bits are the same
/// either way.
#[inline(always)]
fn dots_in_fixed_order_as_built(
    c: &mut [f32],
    a: &[f32],
    b: &[f32],
    p: Product,
    acc: bool,
) -> bool {
    let Product { m, k, n, .. } = p;
    let a_rows = p.a == Layout::AsIs || m == 1; // a's rows are contiguous
    let write = |c: &mut f32, d: f32| *c = if acc { d + *c } else { d };
    if n == 1 && a_rows && m <= 256 {
        for (r, c) in c.iter_mut().enumerate() {
            *c = hdot_v3(&a[r * k..(r + 1) * k], b, acc.then_some(*c));
        }
        return true;
    }
    if n > 1 && p.b == Layout::Transposed && a_rows && m * n <= 256 {
        for (i, row) in c.chunks_exact_mut(n).enumerate() {
            for (j, c) in row.iter_mut().enumerate() {
                *c = hdot_v3(
                    &a[i * k..(i + 1) * k],
                    &b[j * k..(j + 1) * k],
                    acc.then_some(*c),
                );
            }
        }
        return true;
    }
    if k > 2 && n == 1 && p.a == Layout::AsIs {
        for (r, c) in c.iter_mut().enumerate() {
            write(c, dot_v3(&a[r * k..(r + 1) * k], b));
        }
        return true;
    }
    if k > 2 && m == 1 && n > 1 && p.b == Layout::Transposed {
        for (j, c) in c.iter_mut().enumerate() {
            write(c, dot_v3(a, &b[j * k..(j + 1) * k]));
        }
        return true;
    }
    false
}

/// A dot product in the order of gemm's 256-bit horizontal kernel (gemm-f32 0.19's `microkernel::fma`
/// `hx1x1`), plus `c` when given: over blocks of 1,024, one accumulator of eight lanes, each lane a fused
/// multiply-add chain over every 8th element (the last, partial group read with zeros in the missing lanes),
/// its lanes summed as ((a0 + a4) + (a2 + a6)) + ((a1 + a5) + (a3 + a7)); each block's sum is the output,
/// then added to it (a fused multiply-add by 1, which rounds as the sum). `tests/fused.rs` checks it bit
/// for bit against gemm-f32's own kernel.
#[inline(always)]
pub fn hdot_v3(x: &[f32], y: &[f32], c: Option<f32>) -> f32 {
    const LANES: usize = 8;
    assert_eq!(x.len(), y.len(), "dot lengths");
    let mut out = c;
    for (xb, yb) in x.chunks(1024).zip(y.chunks(1024)) {
        let mut a = [0f32; LANES];
        for (xs, ys) in xb.chunks(LANES).zip(yb.chunks(LANES)) {
            for (l, v) in a.iter_mut().enumerate() {
                let (xv, yv) = (xs.get(l).copied(), ys.get(l).copied());
                *v = xv.unwrap_or(0.0).mul_add(yv.unwrap_or(0.0), *v);
            }
        }
        let s: [f32; 4] = std::array::from_fn(|l| a[l] + a[l + 4]);
        let r = (s[0] + s[2]) + (s[1] + s[3]);
        out = Some(match out {
            None => r,
            Some(d) => r + d,
        });
    }
    out.unwrap_or(0.0)
}

/// A dot product in the order of gemm's 256-bit matrix-vector product (gemm-common 0.19's
/// `gemv::mixed_gemv_rowmajor` on `V3`): eight accumulators of eight lanes, each lane a fused multiply-add
/// chain over every 64th element; the accumulators summed pairwise (0+1, 2+3, 4+5, 6+7, then 0+2, 4+6, then
/// 0+4); the remaining whole groups of eight fused into the first; its lanes summed left to right; the last
/// k mod 8 elements fused in one by one. `tests/fused.rs` checks it bit for bit against gemm-common's code.
#[inline(always)]
pub fn dot_v3(x: &[f32], y: &[f32]) -> f32 {
    const LANES: usize = 8;
    const GROUP: usize = 8 * LANES;
    assert_eq!(x.len(), y.len(), "dot lengths");
    let k = x.len();
    let (k_group, k_lanes) = (k / GROUP * GROUP, k / LANES * LANES);
    let mut acc = [[0f32; LANES]; 8];
    let mut d = 0;
    while d < k_group {
        for (j, a) in acc.iter_mut().enumerate() {
            let at = d + j * LANES;
            for (l, v) in a.iter_mut().enumerate() {
                *v = x[at + l].mul_add(y[at + l], *v);
            }
        }
        d += GROUP;
    }
    let add =
        |a: [f32; LANES], b: [f32; LANES]| -> [f32; LANES] { std::array::from_fn(|l| a[l] + b[l]) };
    let (a01, a23, a45, a67) = (
        add(acc[0], acc[1]),
        add(acc[2], acc[3]),
        add(acc[4], acc[5]),
        add(acc[6], acc[7]),
    );
    let mut a = add(add(a01, a23), add(a45, a67));
    while d < k_lanes {
        for (l, v) in a.iter_mut().enumerate() {
            *v = x[d + l].mul_add(y[d + l], *v);
        }
        d += LANES;
    }
    let mut s = a[0];
    for v in &a[1..] {
        s += v;
    }
    while d < k {
        s = x[d].mul_add(y[d], s);
        d += 1;
    }
    s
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
