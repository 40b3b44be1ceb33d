//! Frozen-inference weights of the network with consecutive Linear layers folded, and the fast
//! CPU forward pass that uses them.
//!
//! **Folding.** Between two subgraph layers the network computes `x = h A_i^T + spread(m B_i^T +
//! c_i)` (the `Linear(2d -> d)` on `[h, max]`, split as in [`crate::policy::model`]) and then the
//! next layer's `pre = x W_{i+1}^T`. Both are linear, so with `G_i = W_{i+1} A_i`,
//! `H_i = W_{i+1} B_i` and `g_i = W_{i+1} c_i` (computed once, when the policy is frozen):
//!
//! `pre_{i+1} = h G_i^T + spread(m H_i^T + g_i)`
//!
//! One `(N, d) x (d, d)` GEMM per point and layer instead of two: with 3 layers the per-point
//! work drops from 5 to 3 GEMMs (the first layer's Linear is already folded into the `k = 3`
//! input embedding, whose `(W_1 W_in)` and `(pos + b_in) W_1^T` are also precomputed here).
//!
//! **Chunks.** Every element's points only meet in that element's max, so the CPU path runs the
//! subgraph on consecutive chunks of elements of at most [`CHUNK_ROWS`] points. At batch 256 one
//! `(N, d)` intermediate is about 15 MB; a chunk's are 1 MB, so each GEMM's output is still in
//! L2 when the fused kernel (`policy::fused`) that follows reads it, and the batch-256
//! pass runs at the speed of batch 32 instead of falling out of cache.
//!
//! **Attention.** The ego is the only query, so the key and value projections of every element
//! (`2 E d^2` multiply-adds) move to the query side (`2 B d^2`): per head `h`,
//! `q_h . (W_k,h k_s + b_k,h) = (W_k,h^T q_h) . k_s + const` (the constant cancels in the
//! softmax) and `sum_s a_s (W_v,h e_s + b_v,h) = W_v,h (sum_s a_s e_s) + b_v,h` (the weights sum
//! to 1). With about 12 elements per instance that is 12x fewer FLOPs in the projections.
//!
//! The function is the same as the training path's ([`UrbanDriver::forward`]); only the
//! floating-point rounding differs (about 1e-6 relative). Every matrix is stored transposed and
//! contiguous, so each product is a plain row-major GEMM with no copy. Other devices than the
//! CPU run the folded subgraph with plain candle ops and the model's own tail.
//!
//! Training keeps the unfolded path: its weights change every step and its batches are small,
//! where folding (`d^3` per layer) would cost more than it saves.

use candle_core::{DType, Tensor};

use crate::policy::error::Error;
use crate::policy::features::ModelInputs;
use crate::policy::fused::{
    AddNormReluMax, BiasAct, Chunk, EgoAttention, EmbedNormReluMax, MaxAddNormalize,
};
use crate::policy::model::{Segments, UrbanDriver, bias_of};
use crate::policy::ops::matmul;

/// Points per chunk of the CPU subgraph: `(1024, 256)` f32 is 1 MB, so a chunk's matrices and
/// the layer's weights stay within a 2 MB L2 (see the module doc).
pub const CHUNK_ROWS: usize = 1024;

/// One layer's folded weights (see the module doc).
#[derive(Debug)]
struct FoldedLayer {
    norm_w: Tensor,
    norm_b: Tensor,
    /// Host copies of the LayerNorm weights for the fused CPU kernels.
    norm_w_host: Vec<f32>,
    norm_b_host: Vec<f32>,
    /// `(d, d)`: `G_i^T`, or `A_L^T` for the last layer.
    point: Tensor,
    /// `(d, d)`: `H_i^T`, or `B_L^T` for the last layer.
    elem: Tensor,
    /// `(d,)`: `g_i`, or `c_L` for the last layer.
    bias: Tensor,
    bias_host: Vec<f32>,
}

/// The tail's weights for the CPU path: the attention rewritten as in the module doc, every
/// Linear transposed, biases on the host for the in-place epilogues.
#[derive(Debug)]
struct FoldedTail {
    /// `(d, d)` and `(d,)`: the query projection; `q_scale` is `1 / sqrt(d_head)` per column.
    wq: Tensor,
    bq: Vec<f32>,
    q_scale: Vec<f32>,
    /// `(heads, d_head, d)`: each head's rows of the key projection.
    wk: Tensor,
    /// `(types, d)`: the type embedding added to the keys.
    types: Vec<f32>,
    /// `(heads, d, d_head)`: each head's rows of the value projection, transposed.
    wv: Tensor,
    bv: Vec<f32>,
    wo: Tensor,
    bo: Vec<f32>,
    mlp1: Tensor,
    b1: Vec<f32>,
    mlp2: Tensor,
    b2: Vec<f32>,
    head: Tensor,
    bh: Vec<f32>,
    /// `(outputs,)`: the fixed output scale.
    scale: Vec<f32>,
}

/// Precomputed inference weights of a frozen [`UrbanDriver`] (see the module doc).
#[derive(Debug)]
pub struct FoldedWeights {
    /// `(3, d)`: `(W_1 W_in)^T`.
    input: Tensor,
    /// `(max_points, d)`: `(pos + b_in) W_1^T`.
    table: Tensor,
    input_host: Vec<f32>,
    table_host: Vec<f32>,
    layers: Vec<FoldedLayer>,
    tail: FoldedTail,
    /// Points per chunk of the CPU subgraph ([`CHUNK_ROWS`] unless set).
    chunk_rows: usize,
}

fn host(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
}

/// `l`'s weight transposed `(in, out)` and its bias on the host.
fn linear_t(l: &candle_nn::Linear) -> candle_core::Result<(Tensor, Vec<f32>)> {
    Ok((l.weight().t()?.contiguous()?, host(bias_of(l)?)?))
}

impl FoldedWeights {
    /// Folds `model`'s current weights; recompute after the weights change.
    pub fn new(model: &UrbanDriver) -> Result<Self, Error> {
        Ok(Self::fold(model)?)
    }

    /// Sets the points per chunk of the CPU subgraph (at least 1; [`CHUNK_ROWS`] by default).
    /// The outputs do not depend on it, only the speed does.
    pub fn with_chunk_rows(mut self, rows: usize) -> Self {
        self.chunk_rows = rows.max(1);
        self
    }

    fn fold(model: &UrbanDriver) -> candle_core::Result<Self> {
        let d = model.cfg.d_model;
        let Some(first) = model.layers.first() else {
            candle_core::bail!("the model has no subgraph layer")
        };
        let w1 = first.linear.weight();
        let input = matmul(w1, model.input_embed.weight())?.t()?.contiguous()?;
        let table = matmul(
            &model.pos.broadcast_add(bias_of(&model.input_embed)?)?,
            &w1.t()?,
        )?;
        let mut layers = Vec::with_capacity(model.layers.len());
        for (i, layer) in model.layers.iter().enumerate() {
            let wr = layer.remap.weight();
            let a = wr.narrow(1, 0, d)?; // A_i (d, d)
            let b = wr.narrow(1, d, d)?; // B_i (d, d)
            let c = bias_of(&layer.remap)?;
            let (point, elem, bias) = match model.layers.get(i + 1) {
                Some(next) => {
                    let w = next.linear.weight();
                    // G^T = A^T W^T, H^T = B^T W^T, g = c W^T.
                    let wt = w.t()?;
                    (
                        matmul(&a.t()?, &wt)?,
                        matmul(&b.t()?, &wt)?,
                        matmul(&c.unsqueeze(0)?, &wt)?.squeeze(0)?,
                    )
                }
                None => (a.t()?, b.t()?, c.clone()),
            };
            layers.push(FoldedLayer {
                norm_w_host: host(&layer.norm_w)?,
                norm_b_host: host(&layer.norm_b)?,
                norm_w: layer.norm_w.clone(),
                norm_b: layer.norm_b.clone(),
                point: point.contiguous()?,
                elem: elem.contiguous()?,
                bias_host: host(&bias)?,
                bias: bias.contiguous()?,
            });
        }
        let heads = model.cfg.heads;
        let dh = d / heads;
        let (wq, bq) = linear_t(&model.q)?;
        let (_, bv) = linear_t(&model.v)?;
        let (wo, bo) = linear_t(&model.o)?;
        let (mlp1, b1) = linear_t(&model.mlp1)?;
        let (mlp2, b2) = linear_t(&model.mlp2)?;
        let (head, bh) = linear_t(&model.head)?;
        let tail = FoldedTail {
            wq,
            bq,
            q_scale: vec![(1.0 / (dh as f64).sqrt()) as f32; d],
            wk: model.k.weight().reshape((heads, dh, d))?.contiguous()?,
            types: host(&model.type_embedding)?,
            wv: model
                .v
                .weight()
                .reshape((heads, dh, d))?
                .transpose(1, 2)?
                .contiguous()?,
            bv,
            wo,
            bo,
            mlp1,
            b1,
            mlp2,
            b2,
            head,
            bh,
            scale: host(&model.scale)?,
        };
        Ok(Self {
            input_host: host(&input)?,
            table_host: host(&table)?,
            input,
            table,
            layers,
            tail,
            chunk_rows: CHUNK_ROWS,
        })
    }
}

impl UrbanDriver {
    /// `(batch, outputs)` like [`forward`](Self::forward) in [`Mode::Infer`](crate::policy::model::Mode::Infer), with `folded`
    /// (which must come from this model's current weights).
    pub fn forward_folded(&self, x: &ModelInputs, folded: &FoldedWeights) -> Result<Tensor, Error> {
        if x.rows.device().is_cpu() && x.rows.dtype() == DType::F32 {
            let e = subgraph_chunked(self, x, folded)?;
            return Ok(tail_fused(self, &e, x, &folded.tail)?);
        }
        let e = subgraph_folded(self, x, &Segments::new(&x.levels), folded)?;
        Ok(self.tail(&e, x)?)
    }
}

fn subgraph_folded(
    model: &UrbanDriver,
    x: &ModelInputs,
    seg: &Segments,
    f: &FoldedWeights,
) -> candle_core::Result<Tensor> {
    let mut pre = matmul(&x.rows, &f.input)?.add(&f.table.index_select(&x.row_point, 0)?)?;
    let last = f.layers.len().saturating_sub(1);
    for (i, l) in f.layers.iter().enumerate() {
        let h = model.layer_norm(&pre, &l.norm_w, &l.norm_b)?.relu()?;
        let per_elem = matmul(&seg.max(&h)?, &l.elem)?.broadcast_add(&l.bias)?; // (E, d)
        let xp = matmul(&h, &l.point)?; // (N, d)
        if i == last {
            return seg.max(&xp)?.add(&per_elem);
        }
        pre = xp.add(&per_elem.index_select(&x.row_elem, 0)?)?;
    }
    candle_core::bail!("the model has no subgraph layer")
}

/// `(E, d)`: the normalised elements (the subgraph plus the tail's L2 normalisation), on the
/// CPU, one [`Chunk`] at a time: per chunk and layer one GEMM over the points, one over the
/// elements and one fused pass (`policy::fused`) for everything in between.
fn subgraph_chunked(
    model: &UrbanDriver,
    x: &ModelInputs,
    f: &FoldedWeights,
) -> candle_core::Result<Tensor> {
    let eps = model.cfg.layer_norm_eps as f32;
    let Some(first) = f.layers.first() else {
        candle_core::bail!("the model has no subgraph layer")
    };
    let chunks = Chunk::plan(&x.levels, f.chunk_rows);
    let mut outs = Vec::with_capacity(chunks.len());
    for c in &chunks {
        let (rows, e) = (c.rows(), c.elements());
        let embed = EmbedNormReluMax {
            input: &f.input_host,
            table: &f.table_host,
            weight: &first.norm_w_host,
            bias: &first.norm_b_host,
            eps,
            batch_levels: &x.levels,
            chunk: c,
        };
        let mut hm = x.rows.apply_op2_no_bwd(&x.row_point, &embed)?; // (rows + e, d)
        for (i, l) in f.layers.iter().enumerate() {
            let per_elem = matmul(&hm.narrow(0, rows, e)?, &l.elem)?; // (e, d), bias not added
            let xp = matmul(&hm.narrow(0, 0, rows)?, &l.point)?; // (rows, d)
            match f.layers.get(i + 1) {
                Some(next) => {
                    let op = AddNormReluMax {
                        elem_bias: &l.bias_host,
                        weight: &next.norm_w_host,
                        bias: &next.norm_b_host,
                        eps,
                        chunk: c,
                    };
                    hm = xp.apply_op2_no_bwd(&per_elem, &op)?;
                }
                None => {
                    let op = MaxAddNormalize {
                        elem_bias: &l.bias_host,
                        chunk: c,
                    };
                    outs.push(xp.apply_op2_no_bwd(&per_elem, &op)?);
                }
            }
        }
    }
    match outs.len() {
        0 => candle_core::bail!("no valid element in the batch"),
        1 => Ok(outs.swap_remove(0)),
        _ => Tensor::cat(&outs, 0),
    }
}

/// `(batch, outputs)` from the normalised elements `e` `(E, d)`: the rewritten attention (see
/// the module doc), then the MLP and the head, with in-place epilogues.
fn tail_fused(
    model: &UrbanDriver,
    e: &Tensor,
    x: &ModelInputs,
    t: &FoldedTail,
) -> candle_core::Result<Tensor> {
    let (b, d, heads) = (x.batch, model.cfg.d_model, model.cfg.heads);
    let dh = d / heads;
    let epilogue = |m: &Tensor, bias: &[f32], scale: &[f32], relu: bool| {
        m.inplace_op1(&BiasAct { bias, scale, relu })
    };
    let q = matmul(&e.index_select(&x.ego_row, 0)?, &t.wq)?; // (b, d)
    epilogue(&q, &t.bq, &t.q_scale, false)?;
    let q = q.reshape((b, heads, dh))?.transpose(0, 1)?.contiguous()?; // (heads, b, dh)
    let r = matmul(&q, &t.wk)?; // (heads, b, d)
    let slot_row: Vec<u32> = x.slot_row.to_vec1()?;
    let elem_type: Vec<u32> = x.elem_type.to_vec1()?;
    let att = EgoAttention {
        slot_row: &slot_row,
        elem_type: &elem_type,
        types: &t.types,
        slots: x.slots,
    };
    let u = e.apply_op2_no_bwd(&r, &att)?; // (heads, b, d)
    let out = matmul(&u, &t.wv)? // (heads, b, dh)
        .transpose(0, 1)?
        .contiguous()?
        .reshape((b, d))?;
    epilogue(&out, &t.bv, &[], false)?;
    let out = matmul(&out, &t.wo)?;
    epilogue(&out, &t.bo, &[], false)?;
    let out = matmul(&out, &t.mlp1)?;
    epilogue(&out, &t.b1, &[], true)?;
    let out = matmul(&out, &t.mlp2)?;
    epilogue(&out, &t.b2, &[], true)?;
    let out = matmul(&out, &t.head)?;
    epilogue(&out, &t.bh, &t.scale, false)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use candle_core::Device;
    use candle_nn::{VarBuilder, VarMap};
    use drfsearch_sim::zarr::ZarrDataset;

    use super::*;
    use crate::policy::features::FeatureBatch;
    use crate::policy::model::{HeadKind, Mode, ModelConfig, Preset};
    use crate::policy::train::{TrainConfig, windows_from_scene};
    use crate::policy::{params, probe};

    fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("to host");
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Training windows of the real sample scene, one every `stride` frames.
    fn sample_windows(stride: usize) -> Vec<drfsearch_sim::scenario::Scenario> {
        let path = drfsearch_sim::testdata::require_lyft_sample();
        let scene = ZarrDataset::open(&path)
            .and_then(|d| d.load_scene(0))
            .expect("sample scene");
        windows_from_scene(&scene, &TrainConfig::default(), stride)
    }

    /// A model of `cfg` with seeded weights.
    fn seeded_model(cfg: &ModelConfig, seed: u64) -> UrbanDriver {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = UrbanDriver::new(cfg, vb).expect("model");
        params::init_deterministic(&varmap, seed).expect("init");
        model
    }

    /// Many chunks, one chunk or one element per chunk: the same bits, and the training
    /// forward's function.
    #[test]
    fn chunking_changes_nothing_but_the_speed() {
        let windows = sample_windows(8);
        for preset in [Preset::Small, Preset::UrbanDriver] {
            let cfg = ModelConfig::preset(preset, HeadKind::Waypoints);
            let model = seeded_model(&cfg, 5);
            let folded = FoldedWeights::new(&model).expect("fold");
            probe::with_views(&windows, 0, |views| {
                let mut fb = FeatureBatch::new(cfg.features);
                for v in views {
                    fb.push(v);
                }
                let x = fb.pack(&Device::Cpu).expect("pack");
                let reference = bits(&model.forward(&x, Mode::Infer).expect("reference"));
                let mut folded = folded.with_chunk_rows(usize::MAX);
                assert_eq!(Chunk::plan(&x.levels, usize::MAX).len(), 1);
                let one = bits(&model.forward_folded(&x, &folded).expect("one chunk"));
                for rows in [1, 7, 64, 200, CHUNK_ROWS] {
                    folded = folded.with_chunk_rows(rows);
                    assert!(Chunk::plan(&x.levels, rows).len() > 1);
                    let many = bits(&model.forward_folded(&x, &folded).expect("chunks"));
                    assert_eq!(many, one, "{preset:?}, {rows} rows per chunk");
                }
                let scale = reference
                    .iter()
                    .fold(0f32, |m, &v| m.max(f32::from_bits(v).abs()));
                for (a, b) in reference.iter().zip(&one) {
                    let (a, b) = (f32::from_bits(*a), f32::from_bits(*b));
                    assert!((a - b).abs() <= 1e-4 * scale, "{preset:?}: {a} vs {b}");
                }
            })
            .expect("probe");
        }
    }

    /// An instance's outputs do not depend on what else is in its batch: a batch of any size
    /// gives every instance the bits it gets alone. Sizes cover `SmallMatmul` (up to
    /// `SMALL_ROWS`), candle's GEMM, and both sides of GEMM's small-matrix blocking (64 rows).
    /// This is what lets shards of any size, and workers with any `--batch`, agree bit for bit.
    #[test]
    fn outputs_do_not_depend_on_the_batch() {
        let windows = sample_windows(2);
        assert!(windows.len() >= 70, "{} windows", windows.len());
        for (preset, head) in [
            (Preset::Small, HeadKind::Spline),
            (Preset::UrbanDriver, HeadKind::Spline),
            (Preset::UrbanDriver, HeadKind::Waypoints),
        ] {
            let cfg = ModelConfig::preset(preset, head);
            let model = seeded_model(&cfg, 11);
            let folded = FoldedWeights::new(&model).expect("fold");
            probe::with_views(&windows[..70], 0, |views| {
                let forward = |vs: &[_]| {
                    let mut fb = FeatureBatch::new(cfg.features);
                    for v in vs {
                        fb.push(v);
                    }
                    let x = fb.pack(&Device::Cpu).expect("pack");
                    bits(&model.forward_folded(&x, &folded).expect("forward"))
                };
                let alone: Vec<Vec<u32>> = views
                    .iter()
                    .map(|v| forward(std::slice::from_ref(v)))
                    .collect();
                for n in [2, 4, 5, 8, 64, 65, 70] {
                    let together = forward(&views[..n]);
                    let per = together.len() / n;
                    for (i, a) in alone[..n].iter().enumerate() {
                        assert!(
                            together[i * per..(i + 1) * per] == a[..],
                            "{preset:?} {head:?}: instance {i} in a batch of {n}"
                        );
                    }
                }
            })
            .expect("probe");
        }
    }

    /// The thread count of a policy's forward pass changes nothing but the speed: GEMM splits
    /// its output between threads, never an output value's sum.
    #[test]
    fn outputs_do_not_depend_on_the_thread_count() {
        use crate::policy::{IlPolicy, InferenceOptions};
        let windows = sample_windows(4);
        let cfg = ModelConfig::preset(Preset::UrbanDriver, HeadKind::Spline);
        let policy = |threads: usize| {
            let model = seeded_model(&cfg, 3);
            let opts = InferenceOptions {
                threads,
                ..InferenceOptions::default()
            };
            IlPolicy::from_model(model, &opts).expect("policy")
        };
        let (one, two) = (policy(1), policy(2));
        probe::with_views(&windows, 0, |views| {
            let a = one.predict(views).expect("1 thread");
            let b = two.predict(views).expect("2 threads");
            assert_eq!(a.len(), b.len());
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "outputs differ between 1 and 2 threads"
            );
        })
        .expect("probe");
    }
}
