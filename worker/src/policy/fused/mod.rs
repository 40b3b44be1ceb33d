//! Fused CPU kernels of the frozen forward pass ([`crate::policy::folded`]).
//!
//! At d = 256 a per-point `(rows, d) x (d, d)` GEMM does only 512 FLOPs per output value, so a
//! chain of separate candle ops over the same matrix (gather-add, LayerNorm, ReLU, segment max),
//! each reading, allocating and writing it again, costs about as much as the GEMM itself. These
//! kernels do everything between two GEMMs in one pass over each row while it is in cache:
//! - [`EmbedNormReluMax`]: the folded `k = 3` input embedding plus the point-index table, then
//!   LayerNorm, ReLU and the per-element max, for one chunk of elements (the rows are read from
//!   the batch's packed layout, so no chunk is ever copied out);
//! - [`AddNormReluMax`]: the per-element term (plus its bias) spread over the points, then the
//!   same;
//! - [`MaxAddNormalize`]: the last layer's per-element max plus its per-element term, then the
//!   L2 normalisation scaled by `sqrt(d)` that starts the tail;
//! - [`EgoAttention`]: the single-query attention with the key and value projections moved to
//!   the query side (see [`crate::policy::folded`]), over the valid slots only;
//! - [`BiasAct`]: in place, `(x + bias) * scale`, optionally through a ReLU (a Linear's epilogue);
//! - [`SmallMatmul`]: products with at most [`SMALL_ROWS`] rows (the tail at batch 1).
//!
//! They run on CPU f32 only (no backward) and single-threaded on the caller's thread: candle's
//! own element-wise ops above 64 Ki elements fan out to a global pool sized by
//! `CANDLE_NUM_THREADS`, not by the policy's thread setting, which these kernels avoid.
//! Their loops are compiled for AVX-512 and AVX2 as well and picked at run time ([`simd`]).
//! Reductions use a fixed number of lanes in a fixed order, so the results are deterministic,
//! the same whatever the instruction set, and independent of how the batch is split into chunks.
//!
//! One file per kernel, so that each kernel's loop, its shape checks and its doc comment read
//! together, and this file holds only what they share:
//! - `chunk`: [`Chunk`], the split of a level-packed batch into cache-sized runs of elements;
//! - `embed`, `add_norm`, `normalize`: the three point-row kernels above, in the order the
//!   forward pass runs them;
//! - `attention`: [`EgoAttention`];
//! - `bias_act`, `matmul`: the tail's Linear epilogue and [`SmallMatmul`] (with [`SMALL_ROWS`]
//!   and [`K_BLOCK`]);
//! - here: run-time instruction-set dispatch ([`simd`]), the fixed-order lane reductions every
//!   kernel's determinism rests on, the LayerNorm/ReLU and max-pooling row steps, and the
//!   input checks.
//!
//! The split moved code only: the loops, their order of operations and their inlining
//! attributes are those of the single-file version, so every output is bit-identical.

mod add_norm;
mod attention;
mod bias_act;
mod chunk;
mod embed;
mod matmul;
mod normalize;

use candle_core::{CpuStorage, Layout};

pub(crate) use add_norm::AddNormReluMax;
pub(crate) use attention::EgoAttention;
pub(crate) use bias_act::BiasAct;
pub(crate) use chunk::Chunk;
pub(crate) use embed::EmbedNormReluMax;
pub(crate) use matmul::{K_BLOCK, SMALL_ROWS, SmallMatmul};
pub(crate) use normalize::MaxAddNormalize;

/// Lanes of the vectorisable reductions (a fixed order: results never depend on the data size).
const LANES: usize = 16;

/// Runs `f` compiled for the best instruction set of this CPU, detected at run time (AVX-512 or
/// AVX2 where present): the kernels' plain loops, inlined into it, vectorise to its width. The
/// results do not depend on it: nothing is reassociated, the lane sums keep their fixed order.
#[inline(always)]
fn simd<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: expected f32")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

fn contiguous_u32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [u32]> {
    let CpuStorage::U32(v) = s else {
        candle_core::bail!("{what}: expected u32")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// Sum of `x` in [`LANES`] interleaved partial sums, combined in a fixed order.
#[inline(always)]
fn lane_sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    let mut s = 0f32;
    for &v in it.remainder() {
        s += v;
    }
    acc.iter().fold(0f32, |t, &a| t + a) + s
}

/// Sum of squares of `x`, like [`lane_sum`].
#[inline(always)]
fn lane_sum_sq(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v * v;
        }
    }
    let mut s = 0f32;
    for &v in it.remainder() {
        s += v * v;
    }
    acc.iter().fold(0f32, |t, &a| t + a) + s
}

/// Dot product of `a` and `b`, like [`lane_sum`].
#[inline(always)]
fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut ia = a.chunks_exact(LANES);
    let mut ib = b.chunks_exact(LANES);
    for (x, y) in (&mut ia).zip(&mut ib) {
        for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    let mut s = 0f32;
    for (&u, &v) in ia.remainder().iter().zip(ib.remainder()) {
        s += u * v;
    }
    acc.iter().fold(0f32, |t, &a| t + a) + s
}

#[inline(always)]
fn max_into(dst: &mut [f32], src: &[f32]) {
    for (m, &v) in dst.iter_mut().zip(src) {
        *m = if v > *m { v } else { *m };
    }
}

/// Folds `row`, point `p` of element `j`, into the element maxima `m` (elements in order, `d`
/// wide each): the first point of an element starts its maximum.
#[inline(always)]
fn pool_row(m: &mut Vec<f32>, row: &[f32], p: usize, j: usize) {
    let d = row.len();
    if p == 0 {
        m.extend_from_slice(row);
    } else {
        max_into(&mut m[j * d..(j + 1) * d], row);
    }
}

/// In place: `relu(LayerNorm(row))` with weight `w` and bias `b`.
#[inline(always)]
fn norm_relu(row: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    let inv_d = 1.0 / row.len() as f32;
    let mean = lane_sum(row) * inv_d;
    for o in row.iter_mut() {
        *o -= mean;
    }
    let inv = 1.0 / (lane_sum_sq(row) * inv_d + eps).sqrt();
    for ((o, &w), &b) in row.iter_mut().zip(w).zip(b) {
        let v = *o * inv * w + b;
        *o = if v > 0.0 { v } else { 0.0 };
    }
}

/// Checks a `(rows, d)` matrix against the chunk; returns `d`.
fn check_rows(l: &Layout, rows: usize, what: &str) -> candle_core::Result<usize> {
    let (n, d) = l.shape().dims2()?;
    if n != rows {
        candle_core::bail!("{what}: {n} rows, the chunk has {rows}")
    }
    Ok(d)
}

/// The two inputs of a per-chunk kernel over `(rows, d)` point rows and `(elements, d)`
/// per-element terms with a `(d,)` bias: checked and returned with `d`.
fn rows_and_elements<'a>(
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    chunk: &Chunk,
    elem_bias: &[f32],
    what: &str,
) -> candle_core::Result<(&'a [f32], &'a [f32], usize)> {
    let x = contiguous(s1, l1, what)?;
    let el = contiguous(s2, l2, what)?;
    let d = check_rows(l1, chunk.rows(), what)?;
    if check_rows(l2, chunk.elements(), what)? != d || elem_bias.len() != d {
        candle_core::bail!("{what}: widths do not match d = {d}")
    }
    Ok((x, el, d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_reductions_match_plain_sums_on_exact_values() {
        let x: Vec<f32> = (0..37).map(|i| i as f32).collect();
        assert_eq!(lane_sum(&x), (0..37).sum::<i32>() as f32);
        assert_eq!(lane_sum_sq(&x), (0..37).map(|i| i * i).sum::<i32>() as f32);
        assert_eq!(lane_dot(&x, &x), lane_sum_sq(&x));
    }
}
