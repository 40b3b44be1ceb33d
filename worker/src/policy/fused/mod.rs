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
//! - [`NormRelu`]: `relu(LayerNorm(x))` alone, for the unfolded network's frozen pass.
//!
//! The products between them are [`crate::policy::ops::matmul`]'s.
//!
//! They run on CPU f32 only (no backward) and single-threaded on the caller's thread: candle's
//! own element-wise ops above 64 Ki elements fan out to a global pool sized by
//! `CANDLE_NUM_THREADS`, not by the policy's thread setting, which these kernels avoid.
//! Their loops are compiled for the instruction set [`crate::policy::kernels`] picks (the best
//! of this CPU unless forced). Reductions use a fixed number of lanes in a fixed order, so the
//! results are deterministic, the same whatever the instruction set, and independent of how
//! the batch is split into chunks.
//!
//! One file per kernel, so that each kernel's loop, its shape checks and its doc comment read
//! together, and this file holds only what they share:
//! - `chunk`: [`Chunk`], the split of a level-packed batch into cache-sized runs of elements;
//! - `embed`, `add_norm`, `normalize`: the three point-row kernels above, in the order the
//!   forward pass runs them;
//! - `attention`: [`EgoAttention`];
//! - `bias_act`: the tail's Linear epilogue;
//! - `norm_relu`: [`NormRelu`];
//! - here: the LayerNorm/ReLU and max-pooling row steps, and the input checks.

mod add_norm;
mod attention;
mod bias_act;
mod chunk;
mod embed;
mod norm_relu;
mod normalize;

use candle_core::{CpuStorage, Layout};

use crate::policy::kernels::{lane_sum, lane_sum_sq};

pub(crate) use add_norm::AddNormReluMax;
pub(crate) use attention::EgoAttention;
pub(crate) use bias_act::BiasAct;
pub(crate) use chunk::Chunk;
pub(crate) use embed::EmbedNormReluMax;
pub(crate) use norm_relu::NormRelu;
pub(crate) use normalize::MaxAddNormalize;

/// `s` as the f32 slice `l` covers, which must be contiguous.
pub(crate) fn contiguous<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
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
