//! The Urban Driver network (POLICY.md) with a spline or a waypoint head.
//!
//! `Linear(3 -> d)` plus a sinusoidal point-index embedding; a PointNet-like local subgraph of
//! `subgraph_layers` layers (Linear without bias -> LayerNorm -> ReLU, masked max over points,
//! concat `[x, max]`, `Linear(2d -> d)`); a final masked max per element; L2 normalisation
//! scaled by `sqrt(d)`; a learned type embedding added to the keys; one multi-head attention
//! with the ego element as the only query; an MLP `d -> hidden -> hidden -> outputs`.
//!
//! The computation runs on the packed valid points only ([`ModelInputs`]): every per-point
//! Linear is one `(N, d)` GEMM over the whole batch, masked maxima are contiguous slices, and
//! the elements are scattered back to `(batch, slots)` only for the attention. Three exact
//! algebraic rewrites avoid work without changing the function:
//! - the first subgraph Linear is folded into the input embedding (`W1 (W_in f + b + pos) =
//!   (W1 W_in) f + W1 (b + pos)`), so it costs a `k = 3` product;
//! - `Linear(2d -> d)` on `[x, max]` is `x A^T + max B^T + c`, with the `max` part computed once
//!   per element instead of once per point;
//! - after the last layer, `max_p(x_p A^T + e) = max_p(x_p A^T) + e` (rounding is monotone, so
//!   this is bit-exact too).
//!
//! Every product and every sum over a row, forward and backward, is one of [`crate::policy::ops`]'
//! (a fixed order of operations), so a training run publishes the same weights on every CPU.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::policy::error::Error;
use crate::policy::features::{FeatureConfig, ModelInputs, NUM_ELEMENT_TYPES};
use crate::policy::fused::NormRelu;
use crate::policy::kernels;
use crate::policy::ops::{self, expand_last, linear, matmul, row_sum};
use crate::policy::spline::NUM_COEFFS;

/// Future steps predicted by the waypoint head (1 s at 10 Hz).
pub const WAYPOINT_STEPS: usize = 10;

/// Which output the network is trained to produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadKind {
    /// 9 cubic-Bezier coefficients over the next second (the seed paper).
    Spline,
    /// (x, y, yaw) for each of the next 10 steps (the Urban Driver baseline).
    Waypoints,
}

impl HeadKind {
    pub fn outputs(&self) -> usize {
        match self {
            HeadKind::Spline => NUM_COEFFS,
            HeadKind::Waypoints => 3 * WAYPOINT_STEPS,
        }
    }

    /// Fixed scale of each output (metres for x and y, radians for yaw): the network's last
    /// layer works in units where every target is of order 1.
    pub fn output_scale(&self) -> Vec<f32> {
        const XY_YAW: [f32; 3] = [10.0, 1.0, 0.1];
        match self {
            // [x1, x2, x3, y1, y2, y3, yaw1, yaw2, yaw3]
            HeadKind::Spline => (0..NUM_COEFFS).map(|i| XY_YAW[i / 3]).collect(),
            // [x, y, yaw] per step
            HeadKind::Waypoints => (0..3 * WAYPOINT_STEPS).map(|i| XY_YAW[i % 3]).collect(),
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            HeadKind::Spline => "spline",
            HeadKind::Waypoints => "waypoints",
        }
    }
}

impl std::str::FromStr for HeadKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "spline" => Ok(HeadKind::Spline),
            "waypoints" | "waypoint" => Ok(HeadKind::Waypoints),
            other => Err(Error::InvalidConfig {
                field: "head",
                reason: format!("unknown head `{other}`: expected `spline` or `waypoints`"),
            }),
        }
    }
}

/// Named architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// d = 256, 3 subgraph layers, 8 heads, MLP 1024: Urban Driver's size.
    UrbanDriver,
    /// d = 32, 3 layers, 4 heads, MLP 128: for tests and quick experiments.
    Small,
}

impl std::str::FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "urban-driver" => Ok(Preset::UrbanDriver),
            "small" => Ok(Preset::Small),
            other => Err(Error::InvalidConfig {
                field: "preset",
                reason: format!("unknown preset `{other}`: expected `urban-driver` or `small`"),
            }),
        }
    }
}

/// The network's architecture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub d_model: usize,
    pub subgraph_layers: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub head: HeadKind,
    pub layer_norm_eps: f64,
    pub features: FeatureConfig,
}

impl ModelConfig {
    pub fn preset(preset: Preset, head: HeadKind) -> Self {
        let (d_model, heads, mlp_hidden) = match preset {
            Preset::UrbanDriver => (256, 8, 1024),
            Preset::Small => (32, 4, 128),
        };
        Self {
            d_model,
            subgraph_layers: 3,
            heads,
            mlp_hidden,
            head,
            layer_norm_eps: 1e-5,
            features: FeatureConfig::default(),
        }
    }

    pub fn validate(&self) -> Result<(), Error> {
        let bad = |field: &'static str, reason: &str| Error::InvalidConfig {
            field,
            reason: reason.to_string(),
        };
        if self.d_model == 0 || !self.d_model.is_multiple_of(2) {
            return Err(bad("d_model", "must be positive and even"));
        }
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(bad("heads", "must divide d_model"));
        }
        if self.subgraph_layers == 0 {
            return Err(bad("subgraph_layers", "must be at least 1"));
        }
        if self.mlp_hidden == 0 {
            return Err(bad("mlp_hidden", "must be positive"));
        }
        // Sizes come from manifests too: one whose parameter count does not fit is refused
        // before anything is computed from it.
        if self.checked_parameters().is_none() {
            return Err(bad(
                "d_model",
                "with mlp_hidden and subgraph_layers, too many parameters to count",
            ));
        }
        self.features.validate()
    }

    /// Exact number of learned parameters (`usize::MAX` for sizes [`ModelConfig::validate`]
    /// refuses because the count overflows).
    pub fn num_parameters(&self) -> usize {
        self.checked_parameters().unwrap_or(usize::MAX)
    }

    fn checked_parameters(&self) -> Option<usize> {
        let d = self.d_model;
        let h = self.mlp_hidden;
        let o = self.head.outputs();
        let dd = d.checked_mul(d)?;
        let input = d.checked_mul(4)?;
        // d^2 + 2d + 2d^2 + d
        let layer = dd.checked_mul(3)?.checked_add(d.checked_mul(3)?)?;
        let types = NUM_ELEMENT_TYPES.checked_mul(d)?;
        let attention = dd.checked_add(d)?.checked_mul(4)?;
        // dh + h + h^2 + h + ho + o
        let mlp = [
            d.checked_mul(h)?,
            h,
            h.checked_mul(h)?,
            h,
            h.checked_mul(o)?,
            o,
        ]
        .into_iter()
        .try_fold(0usize, usize::checked_add)?;
        [
            input,
            self.subgraph_layers.checked_mul(layer)?,
            types,
            attention,
            mlp,
        ]
        .into_iter()
        .try_fold(0usize, usize::checked_add)
    }

    /// FLOPs (multiply-adds count 2) of one frozen forward pass as the folded CPU inference path
    /// runs it ([`crate::policy::folded`]), for `points` valid points, `elements` valid elements
    /// and `batch` instances.
    pub fn forward_flops(&self, points: usize, elements: usize, batch: usize) -> f64 {
        let (d, h, n, e, b) = (
            self.d_model as f64,
            self.mlp_hidden as f64,
            points as f64,
            elements as f64,
            batch as f64,
        );
        let layers = self.subgraph_layers as f64;
        // Folded first layer (k = 3), then per layer one per-point GEMM (N d^2: the next layer's
        // Linear folded into this layer's remap, or the last remap) and one per-element GEMM.
        let subgraph = 2.0 * n * 3.0 * d + layers * 2.0 * (n + e) * d * d;
        // The attention with the key and value projections moved to the query side (see
        // `folded`): per instance the query, its pass through the key projection, the value
        // projection of the weighted sum and the output projection (4 B d^2), plus per element
        // and head one score and one weighted sum of length d.
        let heads = self.heads as f64;
        let attention = 4.0 * 2.0 * b * d * d + 2.0 * 2.0 * e * heads * d;
        let mlp = 2.0 * b * (d * h + h * h + h * self.head.outputs() as f64);
        subgraph + attention + mlp
    }
}

/// Whether a forward pass must be differentiable (training) or may use fused kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Train,
    Infer,
}

#[derive(Debug)]
pub(crate) struct SubgraphLayer {
    pub(crate) linear: Linear,
    pub(crate) norm_w: Tensor,
    pub(crate) norm_b: Tensor,
    pub(crate) remap: Linear,
}

/// The network. Build it with [`UrbanDriver::new`] from a `VarBuilder` (a `VarMap` to train,
/// loaded tensors to infer).
#[derive(Debug)]
pub struct UrbanDriver {
    pub(crate) cfg: ModelConfig,
    pub(crate) input_embed: Linear,
    pub(crate) layers: Vec<SubgraphLayer>,
    pub(crate) type_embedding: Tensor,
    pub(crate) q: Linear,
    pub(crate) k: Linear,
    pub(crate) v: Linear,
    pub(crate) o: Linear,
    pub(crate) mlp1: Linear,
    pub(crate) mlp2: Linear,
    pub(crate) head: Linear,
    /// `(max_points, d)` sinusoidal embedding of the point index (constant).
    pub(crate) pos: Tensor,
    /// `(1, outputs)` fixed output scale (constant).
    pub(crate) scale: Tensor,
}

/// l5kit's sinusoidal positional embedding: `[sin(p w_i), cos(p w_i)]`, `w_i = 10000^(-2i/d)`.
fn sinusoidal(points: usize, d: usize, device: &Device) -> candle_core::Result<Tensor> {
    let half = d / 2;
    let mut v = vec![0f32; points * d];
    for p in 0..points {
        for i in 0..half {
            let w = 1.0 / 10000f64.powf((2 * i) as f64 / d as f64);
            let a = p as f64 * w;
            v[p * d + i] = a.sin() as f32;
            v[p * d + half + i] = a.cos() as f32;
        }
    }
    Tensor::from_vec(v, (points, d), device)
}

impl UrbanDriver {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self, Error> {
        cfg.validate()?;
        // A bad `DRFSEARCH_KERNELS` fails here, before any work, not in the first product.
        kernels::process_default().map_err(|e| Error::InvalidConfig {
            field: kernels::KERNELS_VAR,
            reason: e.to_string(),
        })?;
        let d = cfg.d_model;
        let input_embed = candle_nn::linear(3, d, vb.pp("input_embed"))?;
        let mut layers = Vec::with_capacity(cfg.subgraph_layers);
        for i in 0..cfg.subgraph_layers {
            let vb = vb.pp(format!("subgraph.{i}"));
            layers.push(SubgraphLayer {
                linear: candle_nn::linear_no_bias(d, d, vb.pp("linear"))?,
                norm_w: vb.get_with_hints(d, "norm.weight", candle_nn::Init::Const(1.0))?,
                norm_b: vb.get_with_hints(d, "norm.bias", candle_nn::Init::Const(0.0))?,
                remap: candle_nn::linear(2 * d, d, vb.pp("remap"))?,
            });
        }
        let type_embedding = vb.get_with_hints(
            (NUM_ELEMENT_TYPES, d),
            "type_embedding",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        let att = vb.pp("attention");
        let h = cfg.mlp_hidden;
        Ok(Self {
            cfg: *cfg,
            input_embed,
            layers,
            type_embedding,
            q: candle_nn::linear(d, d, att.pp("q"))?,
            k: candle_nn::linear(d, d, att.pp("k"))?,
            v: candle_nn::linear(d, d, att.pp("v"))?,
            o: candle_nn::linear(d, d, att.pp("o"))?,
            mlp1: candle_nn::linear(d, h, vb.pp("mlp.0"))?,
            mlp2: candle_nn::linear(h, h, vb.pp("mlp.1"))?,
            head: candle_nn::linear(h, cfg.head.outputs(), vb.pp("head"))?,
            pos: sinusoidal(cfg.features.max_points(), d, vb.device())?,
            scale: Tensor::from_vec(
                cfg.head.output_scale(),
                (1, cfg.head.outputs()),
                vb.device(),
            )?,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// `(batch, outputs)`: spline coefficients or waypoints per instance.
    pub fn forward(&self, x: &ModelInputs, mode: Mode) -> Result<Tensor, Error> {
        let seg = Segments::new(&x.levels);
        let e = self.subgraph(x, &seg, mode)?;
        Ok(self.tail(&e, x)?)
    }

    pub(crate) fn layer_norm(
        &self,
        t: &Tensor,
        w: &Tensor,
        b: &Tensor,
    ) -> candle_core::Result<Tensor> {
        ops::layer_norm(t, w, b, self.cfg.layer_norm_eps)
    }

    /// `relu(LayerNorm(t))`: differentiable in [`Mode::Train`], one fused pass over the rows on
    /// the CPU in [`Mode::Infer`] (the same function, other rounding).
    fn norm_relu(
        &self,
        t: &Tensor,
        w: &Tensor,
        b: &Tensor,
        mode: Mode,
    ) -> candle_core::Result<Tensor> {
        if mode == Mode::Infer && t.device().is_cpu() && t.dtype() == DType::F32 {
            let (weight, bias): (Vec<f32>, Vec<f32>) = (w.to_vec1()?, b.to_vec1()?);
            let op = NormRelu {
                weight: &weight,
                bias: &bias,
                eps: self.cfg.layer_norm_eps as f32,
            };
            return t.contiguous()?.apply_op1_no_bwd(&op);
        }
        self.layer_norm(t, w, b)?.relu()
    }

    /// `(E, d)`: the local subgraph, one vector per valid element (before normalisation).
    fn subgraph(&self, x: &ModelInputs, seg: &Segments, mode: Mode) -> candle_core::Result<Tensor> {
        let d = self.cfg.d_model;
        let mut h_prev: Option<Tensor> = None;
        let n_layers = self.layers.len();
        for (li, layer) in self.layers.iter().enumerate() {
            let w1 = layer.linear.weight();
            let pre = match &h_prev {
                None => {
                    // Folded input embedding: (W1 W_in) f + (b_in + pos) W1^T.
                    let w_in = self.input_embed.weight();
                    let b_in = bias_of(&self.input_embed)?;
                    let fused = matmul(w1, w_in)?; // (d, 3)
                    let table = matmul(&self.pos.broadcast_add(b_in)?, &w1.t()?)?; // (P, d)
                    matmul(&x.rows, &fused.t()?)?.add(&table.index_select(&x.row_point, 0)?)?
                }
                Some(prev) => matmul(prev, &w1.t()?)?,
            };
            let h = self.norm_relu(&pre, &layer.norm_w, &layer.norm_b, mode)?;
            let agg = seg.max(&h)?; // (E, d)
            let wr = layer.remap.weight();
            let wa = wr.narrow(1, 0, d)?.contiguous()?;
            let wb = wr.narrow(1, d, d)?.contiguous()?;
            let br = bias_of(&layer.remap)?;
            let per_elem = matmul(&agg, &wb.t()?)?.broadcast_add(br)?; // (E, d)
            let xa = matmul(&h, &wa.t()?)?; // (N, d)
            if li + 1 == n_layers {
                return seg.max(&xa)?.add(&per_elem);
            }
            h_prev = Some(xa.add(&per_elem.index_select(&x.row_elem, 0)?)?);
        }
        candle_core::bail!("the model has no subgraph layer")
    }

    /// From the elements `(E, d)` to the outputs: L2 normalisation, attention, MLP, head.
    pub(crate) fn tail(&self, e: &Tensor, x: &ModelInputs) -> candle_core::Result<Tensor> {
        let d = self.cfg.d_model;
        // L2 normalise, scale by sqrt(d).
        let norm = row_sum(&e.sqr()?)?.sqrt()?.maximum(1e-12)?;
        let e = (e.div(&expand_last(&norm, d)?)? * (d as f64).sqrt())?;

        let (b, s, heads) = (x.batch, x.slots, self.cfg.heads);
        let dh = d / heads;
        let types = self.type_embedding.index_select(&x.elem_type, 0)?;
        let k = linear(&e.add(&types)?, &self.k)?;
        let v = linear(&e, &self.v)?;
        let q = linear(&e.index_select(&x.ego_row, 0)?, &self.q)?;
        let pad = Tensor::zeros((1, d), e.dtype(), e.device())?;
        let kp = Tensor::cat(&[&k, &pad], 0)?
            .index_select(&x.slot_row, 0)?
            .reshape((b, s, heads, dh))?;
        let vp = Tensor::cat(&[&v, &pad], 0)?
            .index_select(&x.slot_row, 0)?
            .reshape((b, s, heads, dh))?;
        let q = (q * (1.0 / (dh as f64).sqrt()))?.reshape((b, 1, heads, dh))?;
        // (b, s, heads); the softmax and the weighted sum reduce over the slots (dimension 1).
        let scores = row_sum(&kp.broadcast_mul(&q)?)?
            .squeeze(3)?
            .broadcast_add(&x.attn_bias)?;
        let att = candle_nn::ops::softmax(&scores, 1)?;
        let out = vp
            .mul(&expand_last(&att.unsqueeze(3)?, dh)?)?
            .sum(1)?
            .reshape((b, d))?;
        let out = linear(&out, &self.o)?;
        let out = linear(&out, &self.mlp1)?.relu()?;
        let out = linear(&out, &self.mlp2)?.relu()?;
        let out = linear(&out, &self.head)?.broadcast_mul(&self.scale)?;
        debug_assert_eq!(out.dims(), &[b, self.cfg.head.outputs()]);
        out.to_dtype(DType::F32)
    }
}

pub(crate) fn bias_of(l: &Linear) -> candle_core::Result<&Tensor> {
    match l.bias() {
        Some(b) => Ok(b),
        None => candle_core::bail!("linear layer without the expected bias"),
    }
}

/// The level structure of packed points (see [`ModelInputs`]) grouped for segment maxima:
/// consecutive levels with the same element count form a run whose rows are one contiguous
/// `(levels, count, d)` block, so the max over points costs O(log levels) tensor ops per run and
/// O(runs) overall (a handful: ego, agents and route lengths), independent of the batch size.
#[derive(Debug, Clone)]
pub(crate) struct Segments {
    /// `(first row, levels in the run, elements per level)`, longest elements first.
    runs: Vec<(usize, usize, usize)>,
}

impl Segments {
    pub(crate) fn new(levels: &[usize]) -> Self {
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        let mut row = 0;
        for &c in levels {
            match runs.last_mut() {
                Some(r) if r.2 == c => r.1 += 1,
                _ => runs.push((row, 1, c)),
            }
            row += c;
        }
        Self { runs }
    }

    /// `(E, d)`: max over each element's points of `x` `(N, d)`. Bit-exact whatever the
    /// grouping (max is exact, associative and idempotent).
    pub(crate) fn max(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut m: Option<Tensor> = None;
        for &(row, len, c) in self.runs.iter().rev() {
            // Halve the run: max of the first ceil(r/2) levels with the last ceil(r/2) (they
            // overlap by one level when r is odd, which max(x, x) = x makes harmless).
            let mut blk = x.narrow(0, row, len * c)?;
            let mut r = len;
            while r > 1 {
                let h = r.div_ceil(2);
                blk = blk
                    .narrow(0, 0, h * c)?
                    .maximum(&blk.narrow(0, (r - h) * c, h * c)?)?;
                r = h;
            }
            m = Some(match m {
                None => blk,
                Some(short) => {
                    let cn = short.dim(0)?;
                    let head = blk.narrow(0, 0, cn)?.maximum(&short)?;
                    if c > cn {
                        Tensor::cat(&[&head, &blk.narrow(0, cn, c - cn)?], 0)?
                    } else {
                        head
                    }
                }
            });
        }
        match m {
            Some(m) => Ok(m),
            None => candle_core::bail!("no valid element in the batch"),
        }
    }
}
