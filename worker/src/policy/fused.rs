//! Fused CPU kernels for the memory-bound steps of the frozen subgraph ([`crate::policy::folded`]).
//!
//! At d = 256 a per-point `(N, d) x (d, d)` GEMM does only 512 FLOPs per output value, so a
//! chain of separate candle ops over the same `(N, d)` tensor (gather-add, LayerNorm, ReLU,
//! segment max), each reading, allocating and writing N d floats, costs about as much as the
//! GEMM itself. [`NormReluMax`] does all of them in one pass over each row while it is in cache,
//! and [`SegmentMax`] is the final layer's max alone. Both run on CPU f32 only (no backward);
//! callers use the generic candle path on other devices. Loops run in a fixed order, so the
//! results are deterministic and independent of the batch composition.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Shape};

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: expected f32")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

#[inline]
fn max_into(dst: &mut [f32], src: &[f32]) {
    for (m, &v) in dst.iter_mut().zip(src) {
        *m = if v > *m { v } else { *m };
    }
}

/// The per-element max over the rows of a level-packed `(N, d)` matrix (see
/// [`crate::policy::features::ModelInputs::levels`]) written into `out` `(E, d)`.
fn segment_max_into(x: &[f32], d: usize, levels: &[usize], out: &mut [f32]) {
    let e = levels.first().copied().unwrap_or(0);
    out[..e * d].copy_from_slice(&x[..e * d]);
    let mut row = e;
    for &c in levels.iter().skip(1) {
        for j in 0..c {
            max_into(
                &mut out[j * d..(j + 1) * d],
                &x[(row + j) * d..(row + j + 1) * d],
            );
        }
        row += c;
    }
}

/// `(N + E, d)`: rows `0..N` are `relu(LayerNorm(x + add[index]))` for `x` `(N, d)`, `add`
/// `(K, d)` and `index` `(N,)` u32; rows `N..N+E` are those rows' per-element maxima.
#[derive(Debug)]
pub(crate) struct NormReluMax<'a> {
    pub(crate) weight: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) eps: f32,
    pub(crate) levels: &'a [usize],
}

impl CustomOp3 for NormReluMax<'_> {
    fn name(&self) -> &'static str {
        "norm-relu-max"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "norm-relu-max x")?;
        let add = contiguous(s2, l2, "norm-relu-max add")?;
        let CpuStorage::U32(idx) = s3 else {
            candle_core::bail!("norm-relu-max index: expected u32")
        };
        let Some((i0, i1)) = l3.contiguous_offsets() else {
            candle_core::bail!("norm-relu-max index: expected a contiguous tensor")
        };
        let idx = &idx[i0..i1];
        let (n, d) = l1.shape().dims2()?;
        let (k, d2) = l2.shape().dims2()?;
        let e = self.levels.first().copied().unwrap_or(0);
        if d2 != d || idx.len() != n || self.weight.len() != d || self.bias.len() != d {
            candle_core::bail!("norm-relu-max: shapes do not match ({n}x{d}, {k}x{d2})")
        }
        if self.levels.iter().sum::<usize>() != n {
            candle_core::bail!("norm-relu-max: levels do not add up to {n} rows")
        }
        let mut out = vec![0f32; (n + e) * d];
        let (h, m) = out.split_at_mut(n * d);
        let inv_d = 1.0 / d as f32;
        for (r, hr) in h.chunks_exact_mut(d).enumerate() {
            let a = idx[r] as usize;
            if a >= k {
                candle_core::bail!("norm-relu-max: index {a} out of {k} rows")
            }
            let xr = &x[r * d..(r + 1) * d];
            let ar = &add[a * d..(a + 1) * d];
            let mut sum = 0f32;
            for ((o, &u), &v) in hr.iter_mut().zip(xr).zip(ar) {
                *o = u + v;
                sum += *o;
            }
            let mean = sum * inv_d;
            let mut var = 0f32;
            for o in hr.iter_mut() {
                *o -= mean;
                var += *o * *o;
            }
            let inv = 1.0 / (var * inv_d + self.eps).sqrt();
            for ((o, &w), &b) in hr.iter_mut().zip(self.weight).zip(self.bias) {
                let v = *o * inv * w + b;
                *o = if v > 0.0 { v } else { 0.0 };
            }
        }
        segment_max_into(h, d, self.levels, m);
        Ok((CpuStorage::F32(out), Shape::from((n + e, d))))
    }
}

/// `(E, d)`: the per-element max over the rows of a level-packed `(N, d)` f32 matrix.
#[derive(Debug)]
pub(crate) struct SegmentMax<'a> {
    pub(crate) levels: &'a [usize],
}

impl CustomOp1 for SegmentMax<'_> {
    fn name(&self) -> &'static str {
        "segment-max"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "segment-max x")?;
        let (n, d) = l.shape().dims2()?;
        if self.levels.iter().sum::<usize>() != n {
            candle_core::bail!("segment-max: levels do not add up to {n} rows")
        }
        let e = self.levels.first().copied().unwrap_or(0);
        let mut out = vec![0f32; e * d];
        segment_max_into(x, d, self.levels, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((e, d))))
    }
}
