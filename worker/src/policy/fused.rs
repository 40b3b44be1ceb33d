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

use candle_core::{CpuStorage, CustomOp2, InplaceOp1, Layout, Shape};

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

/// One chunk of elements of a batch: elements `start..end` of the packed order
/// ([`crate::policy::features::ModelInputs::levels`]). Its rows, taken level by level, are a
/// contiguous slice of every level of the batch, and are stored the same way (level-major) in
/// the chunk's own matrices: `levels[p]` = the chunk's elements with more than `p` points.
#[derive(Debug, Clone)]
pub(crate) struct Chunk {
    pub(crate) start: usize,
    pub(crate) end: usize,
    pub(crate) levels: Vec<usize>,
}

impl Chunk {
    pub(crate) fn rows(&self) -> usize {
        self.levels.iter().sum()
    }

    pub(crate) fn elements(&self) -> usize {
        self.end - self.start
    }

    /// Splits the batch's elements (with `levels` as in `ModelInputs`) into consecutive chunks
    /// of at most `max_rows` rows each (or one element, if it alone has more).
    pub(crate) fn plan(levels: &[usize], max_rows: usize) -> Vec<Chunk> {
        let e = levels.first().copied().unwrap_or(0);
        // Points of element i: the levels it appears in (levels are non-increasing).
        let count = |i: usize| levels.partition_point(|&l| l > i);
        let mut chunks = Vec::new();
        let (mut start, mut rows) = (0, 0);
        for i in 0..e {
            let c = count(i);
            if rows + c > max_rows && i > start {
                chunks.push(Self::new(levels, start, i));
                (start, rows) = (i, 0);
            }
            rows += c;
        }
        if e > start {
            chunks.push(Self::new(levels, start, e));
        }
        chunks
    }

    fn new(levels: &[usize], start: usize, end: usize) -> Self {
        let levels = levels
            .iter()
            .map(|&l| l.min(end).saturating_sub(start))
            .take_while(|&c| c > 0)
            .collect();
        Self { start, end, levels }
    }

    /// Calls `f(row, level, element)` for the chunk's rows in order: `row` counts the chunk's
    /// rows, `level` is the point index within the element (after the packing's compaction) and
    /// `element` the chunk-local element index.
    #[inline(always)]
    fn for_each_row(&self, mut f: impl FnMut(usize, usize, usize)) {
        let mut row = 0;
        for (p, &c) in self.levels.iter().enumerate() {
            for j in 0..c {
                f(row, p, j);
                row += 1;
            }
        }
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
        );
        out.extend_from_slice(&m);
        Ok((CpuStorage::F32(out), Shape::from((rows + e, d))))
    }
}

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
        );
        out.extend_from_slice(&m);
        Ok((CpuStorage::F32(out), Shape::from((rows + e, d))))
    }
}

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
        );
        Ok((CpuStorage::F32(out), Shape::from((e, d))))
    }
}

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
        );
        Ok((CpuStorage::F32(out), Shape::from((heads, b, d))))
    }
}

/// Rows up to which [`SmallMatmul`] replaces a GEMM call.
pub(crate) const SMALL_ROWS: usize = 4;

/// Inner dimension of one GEMM call in the tail (see [`crate::policy::folded`]'s `matmul`):
/// deeper products are split into blocks this deep and the partial products added in order.
/// gemm blocks the inner dimension itself above 512, by a depth that depends on the output's
/// shape; at most 512 deep, every output value is one fused multiply-add chain over `k` in
/// order, whatever the number of rows, and [`SmallMatmul`] computes exactly that chain.
pub(crate) const K_BLOCK: usize = 512;

/// `x w` for `x` `(m, k)` and `w` `(k, n)`, or batched `(b, m, k) x (b, k, n)`, with few rows
/// (the tail at batch 1). Bit for bit what candle's GEMM gives each row of a bigger matrix:
/// per block of [`K_BLOCK`] inner indices, a fused multiply-add chain over `k` in order from
/// zero (gemm's micro-kernels accumulate the same way), and the blocks' sums added in order.
/// So an instance's outputs do not depend on how many others share its batch. Nothing is
/// packed, and a candle matmul's fixed cost (about 20 us: it looks up the thread count,
/// reading `/proc/cpuinfo`, unless `RAYON_NUM_THREADS` is set) is avoided; at one row the
/// product is bound by reading `w` either way.
#[derive(Debug)]
pub(crate) struct SmallMatmul;

impl CustomOp2 for SmallMatmul {
    fn name(&self) -> &'static str {
        "small-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "small-matmul x")?;
        let w = contiguous(s2, l2, "small-matmul w")?;
        let (batch, m, k, k2, n) = match (l1.shape().dims(), l2.shape().dims()) {
            (&[m, k], &[k2, n]) => (1, m, k, k2, n),
            (&[b, m, k], &[b2, k2, n]) if b == b2 => (b, m, k, k2, n),
            (a, b) => candle_core::bail!("small-matmul: shapes {a:?} and {b:?} do not match"),
        };
        if k != k2 {
            candle_core::bail!("small-matmul: inner sizes {k} and {k2} differ")
        }
        let n1 = n.max(1);
        let mut out = vec![0f32; batch * m * n];
        let mut block = vec![0f32; if k > K_BLOCK { n } else { 0 }];
        simd(
            #[inline(always)]
            || {
                for (bi, ob) in out.chunks_exact_mut((m * n).max(1)).enumerate() {
                    let wb = &w[bi * k * n..(bi + 1) * k * n];
                    for (i, row) in ob.chunks_exact_mut(n1).enumerate() {
                        let xr = &x[(bi * m + i) * k..(bi * m + i + 1) * k];
                        let blocks = xr.chunks(K_BLOCK).zip(wb.chunks(K_BLOCK * n1));
                        for (j, (xs, ws)) in blocks.enumerate() {
                            let acc: &mut [f32] = if j == 0 { &mut *row } else { &mut block[..] };
                            acc.fill(0.0);
                            for (&a, wr) in xs.iter().zip(ws.chunks_exact(n1)) {
                                for (o, &v) in acc.iter_mut().zip(wr) {
                                    *o = a.mul_add(v, *o);
                                }
                            }
                            if j > 0 {
                                for (o, &p) in row.iter_mut().zip(&block) {
                                    *o += p;
                                }
                            }
                        }
                    }
                }
            },
        );
        let shape = if l1.shape().rank() == 2 {
            Shape::from((m, n))
        } else {
            Shape::from((batch, m, n))
        };
        Ok((CpuStorage::F32(out), shape))
    }
}

/// In place on a contiguous `(rows, n)` matrix: `x = (x + bias) * scale`, then a ReLU if `relu`
/// (`bias` and `scale` `(n,)`; an empty `scale` means 1).
#[derive(Debug)]
pub(crate) struct BiasAct<'a> {
    pub(crate) bias: &'a [f32],
    pub(crate) scale: &'a [f32],
    pub(crate) relu: bool,
}

impl InplaceOp1 for BiasAct<'_> {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        let CpuStorage::F32(v) = s else {
            candle_core::bail!("bias-act: expected f32")
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("bias-act: expected a contiguous tensor")
        };
        let (_, n) = l.shape().dims2()?;
        if self.bias.len() != n || !(self.scale.is_empty() || self.scale.len() == n) {
            candle_core::bail!("bias-act: {} biases for {n} columns", self.bias.len())
        }
        let v = &mut v[a..b];
        simd(
            #[inline(always)]
            || {
                for row in v.chunks_exact_mut(n.max(1)) {
                    for (o, &c) in row.iter_mut().zip(self.bias) {
                        *o += c;
                    }
                    if !self.scale.is_empty() {
                        for (o, &c) in row.iter_mut().zip(self.scale) {
                            *o *= c;
                        }
                    }
                    if self.relu {
                        for o in row.iter_mut() {
                            *o = if *o > 0.0 { *o } else { 0.0 };
                        }
                    }
                }
            },
        );
        Ok(())
    }
}

/// The per-element max over the rows of a whole level-packed batch: the reference for the
/// chunked maxima in the tests.
#[cfg(test)]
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_every_element_and_row_once() {
        // 3 routes of 5 points, 4 agents of 2, 5 egos of 1 (levels as `pack` makes them).
        let levels = [12, 7, 3, 3, 3];
        for max_rows in [1, 4, 6, 10, 100] {
            let chunks = Chunk::plan(&levels, max_rows);
            assert_eq!(chunks.first().map(|c| c.start), Some(0));
            assert_eq!(chunks.last().map(|c| c.end), Some(12));
            assert!(chunks.windows(2).all(|w| w[0].end == w[1].start));
            let rows: usize = chunks.iter().map(Chunk::rows).sum();
            assert_eq!(rows, levels.iter().sum::<usize>());
            for c in &chunks {
                assert!(c.rows() <= max_rows.max(5), "{c:?}");
                assert!(c.levels.windows(2).all(|w| w[0] >= w[1]));
                assert_eq!(c.levels[0], c.elements());
            }
        }
        assert_eq!(Chunk::plan(&levels, 100).len(), 1);
        assert!(Chunk::plan(&[], 10).is_empty());
    }

    #[test]
    fn chunked_maxima_equal_the_whole_batch_maxima() {
        let levels = [12, 7, 3, 3, 3];
        let d = 3;
        let n: usize = levels.iter().sum();
        let x: Vec<f32> = (0..n * d).map(|i| ((i * 37) % 23) as f32 - 11.0).collect();
        let mut whole = vec![0f32; 12 * d];
        segment_max_into(&x, d, &levels, &mut whole);
        let mut offsets = vec![0];
        for &l in &levels {
            offsets.push(offsets.last().copied().unwrap_or(0) + l);
        }
        for c in Chunk::plan(&levels, 6) {
            let mut m = vec![f32::NEG_INFINITY; c.elements() * d];
            c.for_each_row(
                #[inline(always)]
                |_, p, j| {
                    let g = offsets[p] + c.start + j;
                    max_into(&mut m[j * d..(j + 1) * d], &x[g * d..(g + 1) * d]);
                },
            );
            assert_eq!(m, whole[c.start * d..c.end * d]);
        }
    }

    #[test]
    fn small_matmul_matches_candle_on_exact_values() {
        use candle_core::{Device, Tensor};
        let x = Tensor::arange(0f32, 24.0, &Device::Cpu)
            .and_then(|t| t.reshape((2, 3, 4)))
            .expect("x");
        let w = Tensor::arange(-20f32, 20.0, &Device::Cpu)
            .and_then(|t| t.reshape((2, 4, 5)))
            .expect("w");
        let small = x.apply_op2_no_bwd(&w, &SmallMatmul).expect("small");
        let plain = x.matmul(&w).expect("plain");
        let v = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
        assert_eq!(small.dims(), &[2, 3, 5]);
        assert_eq!(v(&small), v(&plain));
        let (x2, w2) = (x.get(1).expect("x2"), w.get(0).expect("w2"));
        let small = x2.apply_op2_no_bwd(&w2, &SmallMatmul).expect("2d");
        assert_eq!(v(&small), v(&x2.matmul(&w2).expect("plain 2d")));
        assert!(x.apply_op2_no_bwd(&x, &SmallMatmul).is_err());
    }

    #[test]
    fn lane_reductions_match_plain_sums_on_exact_values() {
        let x: Vec<f32> = (0..37).map(|i| i as f32).collect();
        assert_eq!(lane_sum(&x), (0..37).sum::<i32>() as f32);
        assert_eq!(lane_sum_sq(&x), (0..37).map(|i| i * i).sum::<i32>() as f32);
        assert_eq!(lane_dot(&x, &x), lane_sum_sq(&x));
    }
}
