//! [`MaxAddNormalize`]: the last layer's per-element max plus its per-element term, then the L2
//! normalisation scaled by `sqrt(d)` that starts the tail.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

use super::{Chunk, max_into, rows_and_elements};
use crate::policy::kernels::{lane_sum_sq, simd};

/// `(elements, d)` for one [`Chunk`]: `v = max_p x + (elem + bias)` per element (`x`
/// `(rows, d)`, `elem` `(elements, d)`), then `v / max(|v|, 1e-12) * sqrt(d)`.
#[derive(Debug)]
pub(crate) struct MaxAddNormalize<'a> {
    pub(crate) elem_bias: &'a [f32],
    pub(crate) chunk: &'a Chunk,
}

impl CustomOp2 for MaxAddNormalize<'_> {
    fn name(&self) -> &'static str {
        "max-add-normalize"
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
            rows_and_elements((s1, l1), (s2, l2), c, self.elem_bias, "max-add-normalize")?;
        let e = c.elements();
        let mut out = Vec::with_capacity(e * d);
        let scale = (d as f32).sqrt();
        simd(
            #[inline(always)]
            || {
                c.for_each_row(
                    #[inline(always)]
                    |r, p, j| {
                        let xr = &x[r * d..(r + 1) * d];
                        if p == 0 {
                            out.extend_from_slice(xr);
                        } else {
                            max_into(&mut out[j * d..(j + 1) * d], xr);
                        }
                    },
                );
                for (mr, er) in out.chunks_exact_mut(d).zip(el.chunks_exact(d)) {
                    for ((o, &v), &b) in mr.iter_mut().zip(er).zip(self.elem_bias) {
                        *o += v + b;
                    }
                    let norm = lane_sum_sq(mr).sqrt().max(1e-12);
                    for o in mr.iter_mut() {
                        *o = *o / norm * scale;
                    }
                }
            },
        )?;
        Ok((CpuStorage::F32(out), Shape::from((e, d))))
    }
}
