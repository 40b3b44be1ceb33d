//! [`EmbedNormReluMax`]: the first point-row kernel, the folded `k = 3` input embedding plus the
//! point-index table, then LayerNorm, ReLU and the per-element max.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

use super::{Chunk, contiguous, contiguous_u32, norm_relu, pool_row};
use crate::policy::kernels::simd;

/// `(rows + elements, d)` for one [`Chunk`]: rows `0..rows` are
/// `relu(LayerNorm(f input + table[point]))` for the chunk's points (features `f` `(N, 3)` f32
/// and point indices `(N,)` u32 of the whole batch, `input` `(3, d)`, `table` `(P, d)`); the
/// last `elements` rows are those rows' per-element maxima.
#[derive(Debug)]
pub(crate) struct EmbedNormReluMax<'a> {
    pub(crate) input: &'a [f32],
    pub(crate) table: &'a [f32],
    pub(crate) weight: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) eps: f32,
    /// The batch's levels (for the rows' positions in the packed inputs).
    pub(crate) batch_levels: &'a [usize],
    pub(crate) chunk: &'a Chunk,
}

impl CustomOp2 for EmbedNormReluMax<'_> {
    fn name(&self) -> &'static str {
        "embed-norm-relu-max"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let f = contiguous(s1, l1, "embed features")?;
        let pt = contiguous_u32(s2, l2, "embed point index")?;
        let d = self.weight.len();
        let n_all: usize = self.batch_levels.iter().sum();
        let points = self.table.len() / d.max(1);
        if l1.shape().dims2()? != (n_all, 3) || pt.len() != n_all {
            candle_core::bail!("embed: inputs do not match the levels ({n_all} rows)")
        }
        if self.input.len() != 3 * d || self.bias.len() != d || self.table.len() != points * d {
            candle_core::bail!("embed: weights do not match d = {d}")
        }
        let c = self.chunk;
        if c.levels.len() > self.batch_levels.len()
            || c.levels
                .iter()
                .zip(self.batch_levels)
                .any(|(&l, &b)| c.start + l > b)
        {
            candle_core::bail!("embed: the chunk does not lie within the batch's levels")
        }
        let (rows, e) = (c.rows(), c.elements());
        let mut offsets = Vec::with_capacity(c.levels.len());
        let mut acc = 0;
        for &l in &self.batch_levels[..c.levels.len()] {
            offsets.push(acc);
            acc += l;
        }
        let mut bad = None;
        c.for_each_row(
            #[inline(always)]
            |_, p, j| {
                let k = pt[offsets[p] + c.start + j] as usize;
                if k >= points {
                    bad = Some(k);
                }
            },
        );
        if let Some(k) = bad {
            candle_core::bail!("embed: point index {k} out of {points}")
        }
        // Built row by row (the maxima apart, then appended): nothing is zeroed first.
        let mut out = Vec::with_capacity((rows + e) * d);
        let mut m = Vec::with_capacity(e * d);
        let (w0, rest) = self.input.split_at(d);
        let (w1, w2) = rest.split_at(d);
        simd(
            #[inline(always)]
            || {
                c.for_each_row(
                    #[inline(always)]
                    |r, p, j| {
                        let g = offsets[p] + c.start + j;
                        let (x0, x1, x2) = (f[3 * g], f[3 * g + 1], f[3 * g + 2]);
                        let k = pt[g] as usize;
                        out.extend_from_slice(&self.table[k * d..(k + 1) * d]);
                        let hr = &mut out[r * d..(r + 1) * d];
                        for (((o, &a), &b), &cc) in hr.iter_mut().zip(w0).zip(w1).zip(w2) {
                            *o += x0 * a + x1 * b + x2 * cc;
                        }
                        norm_relu(hr, self.weight, self.bias, self.eps);
                        pool_row(&mut m, hr, p, j);
                    },
                );
            },
        )?;
        out.extend_from_slice(&m);
        Ok((CpuStorage::F32(out), Shape::from((rows + e, d))))
    }
}
