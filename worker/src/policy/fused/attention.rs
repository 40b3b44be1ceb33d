//! [`EgoAttention`]: the single-query attention of the tail, with the key and value projections
//! moved to the query side (see [`crate::policy::folded`]), over each instance's valid slots.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

use super::contiguous;
use crate::policy::kernels::{lane_dot, simd};

/// `(heads, batch, d)`: for each instance `i` and head `h`, `sum_s a_s e_s` over the instance's
/// valid slots, where `a = softmax_s(r_{h,i} . (e_s + types[type_s]))`. `e` `(E, d)` holds the
/// normalised elements and `r` `(heads, batch, d)` the queries moved through the key projection.
#[derive(Debug)]
pub(crate) struct EgoAttention<'a> {
    /// `(batch * slots)`: the element in each slot, or `E` for an empty one.
    pub(crate) slot_row: &'a [u32],
    /// `(E,)`: each element's type.
    pub(crate) elem_type: &'a [u32],
    /// `(types, d)`: the learned type embedding.
    pub(crate) types: &'a [f32],
    pub(crate) slots: usize,
}

impl CustomOp2 for EgoAttention<'_> {
    fn name(&self) -> &'static str {
        "ego-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let e = contiguous(s1, l1, "attention elements")?;
        let r = contiguous(s2, l2, "attention queries")?;
        let (n_e, d) = l1.shape().dims2()?;
        let (heads, b, d2) = l2.shape().dims3()?;
        let s = self.slots;
        if d2 != d || self.slot_row.len() != b * s || self.elem_type.len() != n_e {
            candle_core::bail!("attention: shapes do not match ({n_e}x{d}, {heads}x{b}x{d2})")
        }
        let n_types = self.types.len() / d.max(1);
        if let Some(&t) = self.elem_type.iter().find(|&&t| t as usize >= n_types) {
            candle_core::bail!("attention: element type {t} out of {n_types}")
        }
        let mut out = vec![0f32; heads * b * d];
        let mut valid: Vec<usize> = Vec::with_capacity(s);
        let mut keys = vec![0f32; s * d];
        let mut scores = vec![0f32; s];
        simd(
            #[inline(always)]
            || {
                for i in 0..b {
                    valid.clear();
                    for &el in &self.slot_row[i * s..(i + 1) * s] {
                        let el = el as usize;
                        if el < n_e {
                            valid.push(el);
                        }
                    }
                    // The keys' inputs: element + type embedding.
                    for (v, &el) in valid.iter().enumerate() {
                        let t = self.elem_type[el] as usize;
                        let kr = &mut keys[v * d..(v + 1) * d];
                        let er = &e[el * d..(el + 1) * d];
                        let tr = &self.types[t * d..(t + 1) * d];
                        for ((k, &x), &y) in kr.iter_mut().zip(er).zip(tr) {
                            *k = x + y;
                        }
                    }
                    let nv = valid.len();
                    for h in 0..heads {
                        let q = &r[(h * b + i) * d..(h * b + i + 1) * d];
                        let sc = &mut scores[..nv];
                        let mut max = f32::NEG_INFINITY;
                        for (v, o) in sc.iter_mut().enumerate() {
                            *o = lane_dot(q, &keys[v * d..(v + 1) * d]);
                            max = max.max(*o);
                        }
                        let mut sum = 0f32;
                        for o in sc.iter_mut() {
                            *o = (*o - max).exp();
                            sum += *o;
                        }
                        let u = &mut out[(h * b + i) * d..(h * b + i + 1) * d];
                        for (&el, &a) in valid.iter().zip(sc.iter()) {
                            let a = a / sum;
                            for (o, &x) in u.iter_mut().zip(&e[el * d..(el + 1) * d]) {
                                *o += a * x;
                            }
                        }
                    }
                }
            },
        )?;
        Ok((CpuStorage::F32(out), Shape::from((heads, b, d))))
    }
}
