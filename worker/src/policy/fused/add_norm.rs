//! [`AddNormReluMax`]: the middle layers' point-row kernel, the per-element term spread over the
//! points, then LayerNorm, ReLU and the per-element max.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

use super::{Chunk, norm_relu, pool_row, rows_and_elements};
use crate::policy::kernels::simd;

/// `(rows + elements, d)` for one [`Chunk`]: rows `0..rows` are
/// `relu(LayerNorm(x + (elem[j] + bias)))` for `x` `(rows, d)` and the per-element term `elem`
/// `(elements, d)` of each row's element `j`; the last `elements` rows are their maxima.
#[derive(Debug)]
pub(crate) struct AddNormReluMax<'a> {
    /// The per-element term's bias `(d,)`.
    pub(crate) elem_bias: &'a [f32],
    pub(crate) weight: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) eps: f32,
    pub(crate) chunk: &'a Chunk,
}

impl CustomOp2 for AddNormReluMax<'_> {
    fn name(&self) -> &'static str {
        "add-norm-relu-max"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let c = self.chunk;
        let (x, el, d) =
            rows_and_elements((s1, l1), (s2, l2), c, self.elem_bias, "add-norm-relu-max")?;
        let (rows, e) = (c.rows(), c.elements());
        if self.weight.len() != d || self.bias.len() != d {
            candle_core::bail!("add-norm-relu-max: LayerNorm widths do not match d = {d}")
        }
        // Built row by row (the maxima apart, then appended): nothing is zeroed first.
        let mut out = Vec::with_capacity((rows + e) * d);
        let mut m = Vec::with_capacity(e * d);
        simd(
            #[inline(always)]
            || {
                c.for_each_row(
                    #[inline(always)]
                    |r, p, j| {
                        out.extend_from_slice(&x[r * d..(r + 1) * d]);
                        let hr = &mut out[r * d..(r + 1) * d];
                        let er = &el[j * d..(j + 1) * d];
                        for ((o, &v), &b) in hr.iter_mut().zip(er).zip(self.elem_bias) {
                            *o += v + b;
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
