//! ResNet-18/-34/-50 backbone with frozen batch norm, as DETR's `Backbone` (torchvision's
//! ResNet with `FrozenBatchNorm2d`, "Deep Residual Learning for Image Recognition", He et al.
//! 2016; ResNet-50 as torchvision's v1.5, stride on the 3x3 convolution).
//!
//! Variable names are torchvision's state-dict keys below the prefix the caller gives
//! (`backbone.0.body` in a DETR/LETR checkpoint): `conv1.weight`, `bn1.{weight, bias,
//! running_mean, running_var}`, `layer1.0.conv1.weight`, `layer1.0.downsample.0.weight`,
//! `layer1.0.downsample.1.*`, ... (no `fc`). The batch-norm tensors are loaded but never
//! trained; each frozen batch norm is applied as a per-channel affine fused into the
//! convolution before it (see [`crate::ops::conv2d_fused`]).
//!
//! For a backbone trained from scratch ([`BackboneNorm::Batch`]) the batch norms train: in
//! training each normalises with its batch's statistics (per channel over batch, height and
//! width) and learns its weight and bias; in inference it uses the running statistics, as
//! PyTorch's `BatchNorm2d` in eval mode, fused into the convolution like the frozen one. The
//! running statistics are not a momentum average of the training steps (whose shards run in
//! parallel, in no fixed order) but population statistics of fixed calibration batches
//! measured after training steps ([`Backbone::calibrate_batch_norm`], "precise BN"), so a run
//! stays reproducible. State-dict keys stay torchvision's.

use std::sync::{Arc, Mutex, OnceLock};

use candle_core::{bail, DType, Result, Tensor, D};
use candle_nn::{init, Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::ops::{
    batch_norm_nchw, conv2d_fused, conv3x3_winograd, max_pool2d_3x3_s2_p1, winograd_pays,
    ConvEpilogue, WinogradWeights,
};

/// The frozen batch norm's epsilon (DETR's `FrozenBatchNorm2d`).
pub const FROZEN_BN_EPS: f32 = 1e-5;
/// The trainable batch norm's epsilon in training (PyTorch's `BatchNorm2d` default).
const BN_EPS: f64 = 1e-5;

/// How the backbone's batch norms behave.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackboneNorm {
    /// DETR's `FrozenBatchNorm2d`: fixed per-channel affine from loaded buffers (identity when
    /// nothing is loaded). For pretrained checkpoints.
    #[default]
    Frozen,
    /// Trainable batch norm: batch statistics in training, running statistics (set by
    /// calibration) in inference. For backbones trained from scratch.
    Batch,
}

/// Output stride of each stage relative to the input (`layer1` .. `layer4`).
const STAGE_STRIDES: [usize; 4] = [4, 8, 16, 32];

/// Which ResNet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ResNetKind {
    /// Basic blocks, [2, 2, 2, 2].
    #[serde(rename = "resnet18")]
    ResNet18,
    /// Basic blocks, [3, 4, 6, 3].
    #[serde(rename = "resnet34")]
    ResNet34,
    /// Bottleneck blocks (expansion 4), [3, 4, 6, 3].
    #[serde(rename = "resnet50")]
    ResNet50,
}

impl ResNetKind {
    /// Parses the reference's `--backbone` names (`resnet18`, `resnet34`, `resnet50`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "resnet18" => Some(Self::ResNet18),
            "resnet34" => Some(Self::ResNet34),
            "resnet50" => Some(Self::ResNet50),
            _ => None,
        }
    }

    /// The reference's name of this network.
    pub fn name(self) -> &'static str {
        match self {
            Self::ResNet18 => "resnet18",
            Self::ResNet34 => "resnet34",
            Self::ResNet50 => "resnet50",
        }
    }

    /// Residual blocks per stage.
    pub fn blocks_per_stage(self) -> [usize; 4] {
        match self {
            Self::ResNet18 => [2, 2, 2, 2],
            Self::ResNet34 | Self::ResNet50 => [3, 4, 6, 3],
        }
    }

    /// Output channels of a block relative to its `planes` (1 basic, 4 bottleneck).
    pub fn expansion(self) -> usize {
        match self {
            Self::ResNet18 | Self::ResNet34 => 1,
            Self::ResNet50 => 4,
        }
    }
}

/// Backbone configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BackboneConfig {
    /// Which ResNet.
    pub kind: ResNetKind,
    /// Channels of the stem and of `layer1`'s `planes` (64 in torchvision; 16 or 32 for the
    /// CPU presets). Stage `i` (1-based) has `base_width * 2^(i-1) * expansion` channels.
    pub base_width: usize,
    /// Stages kept, 1..=4 (`layer1` .. `layerN`); the rest are not built.
    pub num_stages: usize,
    /// First trained stage: the stem (stage 0) and stages `1..train_from_stage` are frozen.
    /// 2 is DETR's choice (`layer2`-`layer4` trained); 0 trains everything; a value above
    /// `num_stages` freezes the whole backbone.
    pub train_from_stage: usize,
    /// Frozen or trainable batch norms.
    #[serde(default)]
    pub norm: BackboneNorm,
}

impl BackboneConfig {
    /// torchvision's network of this kind: width 64, four stages, DETR's freezing.
    pub fn standard(kind: ResNetKind) -> Self {
        Self {
            kind,
            base_width: 64,
            num_stages: 4,
            train_from_stage: 2,
            norm: BackboneNorm::Frozen,
        }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if !(1..=4).contains(&self.num_stages) {
            bail!(
                "backbone: num_stages must be 1..=4, got {}",
                self.num_stages
            );
        }
        if self.base_width == 0 {
            bail!("backbone: base_width must be positive");
        }
        Ok(())
    }

    /// Channels of each kept stage's output.
    pub fn stage_channels(&self) -> Vec<usize> {
        (0..self.num_stages)
            .map(|i| (self.base_width << i) * self.kind.expansion())
            .collect()
    }

    /// Output stride of each kept stage (4, 8, 16, 32).
    pub fn stage_strides(&self) -> Vec<usize> {
        STAGE_STRIDES
            .iter()
            .take(self.num_stages)
            .copied()
            .collect()
    }
}

/// Per-channel sums of a calibration pass (f64).
#[derive(Clone, Debug, Default)]
struct BnCalibration {
    count: f64,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
}

/// A batch norm. In inference (and always when frozen, DETR's `FrozenBatchNorm2d`):
/// `y = x * scale + shift`, `scale = w / sqrt(rv + eps)`, `shift = b - rm * scale`, fused into
/// the convolution. Trainable ([`BackboneNorm::Batch`]): in training `y = (x - mean_B) /
/// sqrt(var_B + eps) * w + b` with the batch's biased statistics, `w` and `b` variables.
#[derive(Clone, Debug)]
struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
    /// The trainable weight and bias (variables) when the norm trains.
    trainable: Option<(Tensor, Tensor)>,
    /// The running-statistics variables, written by calibration.
    running_vars: Option<(candle_core::Var, candle_core::Var)>,
    /// Sums of the calibration pass in progress (`None`: not calibrating); shared by clones.
    calibration: Arc<Mutex<Option<BnCalibration>>>,
}

impl BatchNorm {
    fn new(channels: usize, vb: VarBuilder, trainable: bool) -> Result<Self> {
        let get = |name: &str, value: f64| -> Result<Tensor> {
            vb.get_with_hints(channels, name, Init::Const(value))
        };
        let (w, b, rm, rv) = (
            get("weight", 1.0)?,
            get("bias", 0.0)?,
            get("running_mean", 0.0)?,
            get("running_var", 1.0)?,
        );
        let running_vars = if trainable && rm.is_variable() && rv.is_variable() {
            Some((
                candle_core::Var::from_tensor(&rm)?,
                candle_core::Var::from_tensor(&rv)?,
            ))
        } else {
            None
        };
        Ok(Self {
            trainable: trainable.then(|| (w.clone(), b.clone())),
            weight: w.detach(),
            bias: b.detach(),
            running_mean: rm.detach(),
            running_var: rv.detach(),
            running_vars,
            calibration: Arc::default(),
        })
    }

    /// Training (or calibration) batch norm of `y` `[B, C, H, W]` with the batch's statistics
    /// ([`crate::ops::batch_norm_nchw`]); a calibration pass also adds them to its sums.
    fn forward_batch_stats(&self, y: &Tensor, train: bool) -> Result<Tensor> {
        if let Ok(mut guard) = self.calibration.lock() {
            if let Some(acc) = guard.as_mut() {
                let c = y.dim(1)?;
                let n = (y.elem_count() / c.max(1)) as f64;
                let v = y.detach().to_dtype(DType::F64)?;
                let sum: Vec<f64> = v.sum_keepdim((0, 2, 3))?.flatten_all()?.to_vec1()?;
                let sum_sq: Vec<f64> = v.sqr()?.sum_keepdim((0, 2, 3))?.flatten_all()?.to_vec1()?;
                acc.sum.resize(c, 0.0);
                acc.sum_sq.resize(c, 0.0);
                for k in 0..c {
                    acc.sum[k] += sum[k];
                    acc.sum_sq[k] += sum_sq[k];
                }
                acc.count += n;
            }
        }
        let (w, b) = match (&self.trainable, train) {
            (Some((w, b)), true) => (w.clone(), b.clone()),
            _ => (self.weight.clone(), self.bias.clone()),
        };
        let dt = y.dtype();
        batch_norm_nchw(y, &w.to_dtype(dt)?, &b.to_dtype(dt)?, BN_EPS)
    }

    /// Whether a calibration pass is in progress.
    fn is_calibrating(&self) -> bool {
        self.calibration
            .lock()
            .map(|g| g.is_some())
            .unwrap_or(false)
    }

    fn start_calibration(&self) -> Result<()> {
        let mut g = self
            .calibration
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch-norm calibration lock poisoned".into()))?;
        *g = Some(BnCalibration::default());
        Ok(())
    }

    /// Ends a calibration pass: the population mean and (unbiased) variance become the
    /// running statistics.
    fn finish_calibration(&self) -> Result<()> {
        let acc = self
            .calibration
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch-norm calibration lock poisoned".into()))?
            .take();
        let (Some(acc), Some((rm, rv))) = (acc, &self.running_vars) else {
            return Ok(());
        };
        if acc.count < 2.0 {
            bail!("batch-norm calibration saw no data");
        }
        let mean: Vec<f64> = acc.sum.iter().map(|s| s / acc.count).collect();
        let var: Vec<f64> = acc
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(s2, m)| ((s2 / acc.count - m * m).max(0.0)) * acc.count / (acc.count - 1.0))
            .collect();
        let dev = rm.device();
        let dtype = rm.dtype();
        rm.set(&Tensor::new(mean, dev)?.to_dtype(dtype)?)?;
        rv.set(&Tensor::new(var, dev)?.to_dtype(dtype)?)?;
        Ok(())
    }

    /// [`Self::scale_shift`] as `[C]` tensors computed where the buffers are, in f32 as there,
    /// then cast to `dtype`.
    fn scale_shift_tensors(&self, dtype: DType) -> Result<(Tensor, Tensor)> {
        let f = |t: &Tensor| t.to_dtype(DType::F32);
        let inv_std = f(&self.running_var)?
            .affine(1.0, f64::from(FROZEN_BN_EPS))?
            .sqrt()?
            .recip()?;
        let scale = f(&self.weight)?.broadcast_mul(&inv_std)?;
        let shift = (f(&self.bias)? - f(&self.running_mean)?.broadcast_mul(&scale)?)?;
        Ok((scale.to_dtype(dtype)?, shift.to_dtype(dtype)?))
    }

    /// `(scale, shift)` per channel, read from the current buffer values.
    fn scale_shift(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        // Computed in f32 as DETR does (also for f64 networks: these are constants).
        let v = |t: &Tensor| t.to_dtype(DType::F32)?.to_vec1::<f32>();
        let (w, b, rm, rv) = (
            v(&self.weight)?,
            v(&self.bias)?,
            v(&self.running_mean)?,
            v(&self.running_var)?,
        );
        let scale: Vec<f32> = w
            .iter()
            .zip(&rv)
            .map(|(w, rv)| w * (rv + FROZEN_BN_EPS).sqrt().recip())
            .collect();
        let shift = b
            .iter()
            .zip(&rm)
            .zip(&scale)
            .map(|((b, rm), s)| b - rm * s)
            .collect();
        Ok((scale, shift))
    }
}

/// A bias-free convolution followed by a frozen batch norm, run as one fused op.
#[derive(Clone, Debug)]
struct ConvBn {
    /// `[Cout, Cin, k, k]`; a variable when trained, detached when frozen.
    weight: Tensor,
    bn: BatchNorm,
    stride: usize,
    padding: usize,
    /// Winograd-transformed weights (batch-norm scale folded in), set by
    /// [`Backbone::prepare_inference`] for a 3x3 stride-1 convolution; shared by clones.
    winograd: Arc<OnceLock<WinogradWeights>>,
}

/// torchvision's ResNet initialisation: Kaiming normal, fan-out, ReLU gain.
const CONV_INIT: Init = Init::Kaiming {
    dist: init::NormalOrUniform::Normal,
    fan: init::FanInOut::FanOut,
    non_linearity: init::NonLinearity::ReLU,
};

impl ConvBn {
    #[allow(clippy::too_many_arguments)]
    fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        trainable: bool,
        norm: BackboneNorm,
        conv_vb: VarBuilder,
        bn_vb: VarBuilder,
    ) -> Result<Self> {
        let weight = conv_vb.get_with_hints((c_out, c_in, kernel, kernel), "weight", CONV_INIT)?;
        let weight = if trainable { weight } else { weight.detach() };
        Ok(Self {
            weight,
            bn: BatchNorm::new(c_out, bn_vb, trainable && norm == BackboneNorm::Batch)?,
            stride,
            padding: kernel / 2,
            winograd: Arc::default(),
        })
    }

    /// The weight, detached unless `train` (no graph in inference).
    fn weight_for(&self, train: bool) -> Tensor {
        if train {
            self.weight.clone()
        } else {
            self.weight.detach()
        }
    }

    /// A 3x3, stride-1, padding-1 f32 convolution (the Winograd path's shape).
    fn is_winograd_shape(&self) -> bool {
        self.stride == 1
            && self.padding == 1
            && self.weight.dtype() == DType::F32
            && matches!(self.weight.dims(), [_, _, 3, 3])
    }

    /// Transforms and keeps the weights for the Winograd path (inference of loaded, fixed
    /// weights).
    fn prepare_inference(&self) -> Result<()> {
        // The Winograd path is a CPU op: other devices never take it.
        if self.is_winograd_shape()
            && self.weight.device().is_cpu()
            && self.winograd.get().is_none()
        {
            let (scale, _) = self.bn.scale_shift()?;
            let ww = WinogradWeights::from_tensor(&self.weight, Some(&scale))?;
            // A concurrent caller may have set it first: same values.
            let _ = self.winograd.set(ww);
        }
        Ok(())
    }

    /// `act(bn(conv(x)) + residual)`; `train == false` detaches the weight (no graph).
    fn forward(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
        train: bool,
    ) -> Result<Tensor> {
        // Only trainable norms train or calibrate; frozen ones never take the lock.
        if self.bn.trainable.is_some() && (train || self.bn.is_calibrating()) {
            return self.forward_batch_stats(x, residual, relu, train);
        }
        if !crate::ops::generic::takes_fast_path(x) {
            // The frozen norm's constants stay on the device (no read-back per call).
            let (scale, shift) = self.bn.scale_shift_tensors(x.dtype())?;
            let epi = crate::ops::generic::TensorEpilogue {
                scale: Some(scale),
                shift: Some(shift),
                relu,
            };
            return crate::ops::generic::conv2d_fused(
                x,
                &self.weight_for(train),
                residual,
                self.stride,
                self.padding,
                &epi,
            );
        }
        let (scale, shift) = self.bn.scale_shift()?;
        if !train && self.is_winograd_shape() {
            let &[_, c_in, h, w] = x.dims() else {
                bail!("conv: expected input [B, C, H, W], got {:?}", x.dims());
            };
            let prepared = self.winograd.get();
            if winograd_pays(c_in, self.weight.dim(0)?, h, w, prepared.is_some()) {
                let per_call;
                let ww = match prepared {
                    Some(ww) => ww,
                    // Weights that may still change (a model in training): transform per call.
                    None => {
                        per_call = WinogradWeights::from_tensor(&self.weight, Some(&scale))?;
                        &per_call
                    }
                };
                // The result is a new tensor without a graph, as `train == false` asks.
                return conv3x3_winograd(x, ww, Some(&shift), residual, relu);
            }
        }
        let epi = ConvEpilogue {
            scale: Some(scale),
            shift: Some(shift),
            relu,
        };
        let w = &self.weight_for(train);
        conv2d_fused(x, w, residual, self.stride, self.padding, &epi)
    }

    /// Convolution, batch norm with the batch's statistics, residual, activation: the
    /// trainable batch norm's training path (and its calibration pass).
    fn forward_batch_stats(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
        train: bool,
    ) -> Result<Tensor> {
        let plain = ConvEpilogue {
            scale: None,
            shift: None,
            relu: false,
        };
        let w = &self.weight_for(train);
        let y = conv2d_fused(x, w, None, self.stride, self.padding, &plain)?;
        let mut y = self.bn.forward_batch_stats(&y, train)?;
        if let Some(r) = residual {
            y = (y + r)?;
        }
        if relu {
            y = y.relu()?;
        }
        Ok(y)
    }

    fn is_trainable(&self) -> bool {
        self.weight.is_variable()
    }
}

/// One residual block (torchvision's `BasicBlock` or `Bottleneck`).
#[derive(Clone, Debug)]
enum Block {
    /// 3x3 (stride) -> 3x3, identity or 1x1 downsample.
    Basic {
        conv1: ConvBn,
        conv2: ConvBn,
        downsample: Option<ConvBn>,
    },
    /// 1x1 -> 3x3 (stride) -> 1x1 (x4 channels), identity or 1x1 downsample.
    Bottleneck {
        conv1: ConvBn,
        conv2: ConvBn,
        conv3: ConvBn,
        downsample: Option<ConvBn>,
    },
}

impl Block {
    fn new(
        kind: ResNetKind,
        c_in: usize,
        planes: usize,
        stride: usize,
        trainable: bool,
        norm: BackboneNorm,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c_out = planes * kind.expansion();
        let downsample = if stride != 1 || c_in != c_out {
            let ds = vb.pp("downsample");
            Some(ConvBn::new(
                c_in,
                c_out,
                1,
                stride,
                trainable,
                norm,
                ds.pp("0"),
                ds.pp("1"),
            )?)
        } else {
            None
        };
        let cb = |name: usize, ci: usize, co: usize, k: usize, s: usize| {
            ConvBn::new(
                ci,
                co,
                k,
                s,
                trainable,
                norm,
                vb.pp(format!("conv{name}")),
                vb.pp(format!("bn{name}")),
            )
        };
        Ok(match kind {
            ResNetKind::ResNet18 | ResNetKind::ResNet34 => Block::Basic {
                conv1: cb(1, c_in, planes, 3, stride)?,
                conv2: cb(2, planes, planes, 3, 1)?,
                downsample,
            },
            ResNetKind::ResNet50 => Block::Bottleneck {
                conv1: cb(1, c_in, planes, 1, 1)?,
                conv2: cb(2, planes, planes, 3, stride)?,
                conv3: cb(3, planes, c_out, 1, 1)?,
                downsample,
            },
        })
    }

    fn convs(&self) -> Vec<&ConvBn> {
        match self {
            Block::Basic {
                conv1,
                conv2,
                downsample,
            } => [Some(conv1), Some(conv2), downsample.as_ref()]
                .into_iter()
                .flatten()
                .collect(),
            Block::Bottleneck {
                conv1,
                conv2,
                conv3,
                downsample,
            } => [Some(conv1), Some(conv2), Some(conv3), downsample.as_ref()]
                .into_iter()
                .flatten()
                .collect(),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let identity = |ds: &Option<ConvBn>| -> Result<Tensor> {
            match ds {
                Some(ds) => ds.forward(x, None, false, train),
                None => Ok(x.clone()),
            }
        };
        match self {
            Block::Basic {
                conv1,
                conv2,
                downsample,
            } => {
                let h = conv1.forward(x, None, true, train)?;
                let id = identity(downsample)?;
                conv2.forward(&h, Some(&id), true, train)
            }
            Block::Bottleneck {
                conv1,
                conv2,
                conv3,
                downsample,
            } => {
                let h = conv1.forward(x, None, true, train)?;
                let h = conv2.forward(&h, None, true, train)?;
                let id = identity(downsample)?;
                conv3.forward(&h, Some(&id), true, train)
            }
        }
    }
}

/// The ResNet body: stem (7x7/2 conv, frozen BN, ReLU, 3x3/2 max-pool) and `layer1..layerN`.
#[derive(Clone, Debug)]
pub struct Backbone {
    cfg: BackboneConfig,
    stem: ConvBn,
    stages: Vec<Vec<Block>>,
}

impl Backbone {
    /// Builds the network, taking its variables from `vb` (the caller passes
    /// `vb.pp("backbone").pp("0").pp("body")` for the reference's key names). Frozen parts
    /// (see [`BackboneConfig::train_from_stage`]) and all batch-norm buffers are detached, so an
    /// optimiser over the var map leaves them unchanged.
    pub fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let base = cfg.base_width;
        let stem = ConvBn::new(
            3,
            base,
            7,
            2,
            cfg.train_from_stage == 0,
            cfg.norm,
            vb.pp("conv1"),
            vb.pp("bn1"),
        )?;
        let mut stages = Vec::with_capacity(cfg.num_stages);
        let mut c_in = base;
        for (i, &n_blocks) in cfg
            .kind
            .blocks_per_stage()
            .iter()
            .enumerate()
            .take(cfg.num_stages)
        {
            let planes = base << i;
            let trainable = i + 1 >= cfg.train_from_stage;
            let stage_vb = vb.pp(format!("layer{}", i + 1));
            let mut blocks = Vec::with_capacity(n_blocks);
            for j in 0..n_blocks {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                blocks.push(Block::new(
                    cfg.kind,
                    c_in,
                    planes,
                    stride,
                    trainable,
                    cfg.norm,
                    stage_vb.pp(j),
                )?);
                c_in = planes * cfg.kind.expansion();
            }
            stages.push(blocks);
        }
        Ok(Self {
            cfg: *cfg,
            stem,
            stages,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &BackboneConfig {
        &self.cfg
    }

    /// Channels of each returned feature map (e.g. 64, 128, 256, 512 for ResNet-18 at width 64;
    /// 256 .. 2048 for ResNet-50).
    pub fn stage_channels(&self) -> Vec<usize> {
        self.cfg.stage_channels()
    }

    /// Output stride of each returned feature map (4, 8, 16, 32).
    pub fn stage_strides(&self) -> Vec<usize> {
        self.cfg.stage_strides()
    }

    /// Whether the stem (stage 0) or stage `i` (1-based) has trained weights.
    pub fn stage_is_trainable(&self, stage: usize) -> bool {
        match stage {
            0 => self.stem.is_trainable(),
            i => self
                .stages
                .get(i - 1)
                .and_then(|s| s.first())
                .is_some_and(|b| match b {
                    Block::Basic { conv1, .. } | Block::Bottleneck { conv1, .. } => {
                        conv1.is_trainable()
                    }
                }),
        }
    }

    /// Prepares inference with fixed weights: transforms the 3x3 stride-1 convolutions'
    /// weights once for the Winograd path ([`crate::ops::conv3x3_winograd`]) and keeps them.
    /// Later changes of the weights (an optimiser step, loading other values into the var
    /// map) are not seen by [`Backbone::forward_inference`] afterwards, so call this only on a
    /// model whose weights are final: [`crate::Detector::load`] does. Without it, inference
    /// transforms the weights on every call.
    pub fn prepare_inference(&self) -> Result<()> {
        for conv in self.all_convs() {
            conv.prepare_inference()?;
        }
        Ok(())
    }

    /// Every convolution of the network, stem first.
    fn all_convs(&self) -> Vec<&ConvBn> {
        let mut out = vec![&self.stem];
        for block in self.stages.iter().flatten() {
            out.extend(block.convs());
        }
        out
    }

    /// Whether any batch norm trains ([`BackboneNorm::Batch`] on a trained stage).
    pub fn has_trainable_norm(&self) -> bool {
        self.all_convs().iter().any(|c| c.bn.trainable.is_some())
    }

    /// Sets the running statistics of every trainable batch norm to the population mean and
    /// (unbiased) variance of its input over `batches` (each `[B, 3, H, W]`), every layer
    /// normalising with its batch's statistics as in training ("precise BN"). Frozen batch
    /// norms are left as they are. Deterministic for given weights and batches.
    pub fn calibrate_batch_norm(&self, batches: &[Tensor]) -> Result<()> {
        if !self.has_trainable_norm() || batches.is_empty() {
            return Ok(());
        }
        let convs: Vec<&ConvBn> = self
            .all_convs()
            .into_iter()
            .filter(|c| c.bn.trainable.is_some())
            .collect();
        for c in &convs {
            c.bn.start_calibration()?;
        }
        let run = batches
            .iter()
            .try_for_each(|x| self.run(&x.detach(), false).map(|_| ()));
        // Always leave calibration mode, also after an error.
        let mut finished = Ok(());
        for c in &convs {
            let r = c.bn.finish_calibration();
            if finished.is_ok() {
                finished = r;
            }
        }
        run.and(finished)
    }

    fn run(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        if x.rank() != 4 || x.dim(1)? != 3 {
            bail!("backbone: expected input [B, 3, H, W], got {:?}", x.dims());
        }
        let (h, w) = (x.dim(D::Minus2)?, x.dim(D::Minus1)?);
        if h < 2 || w < 2 {
            bail!("backbone: input {h}x{w} is too small");
        }
        let mut x = self.stem.forward(x, None, true, train)?;
        x = max_pool2d_3x3_s2_p1(&x)?;
        let mut out = Vec::with_capacity(self.stages.len());
        for stage in &self.stages {
            for block in stage {
                x = block.forward(&x, train)?;
            }
            out.push(x.clone());
        }
        Ok(out)
    }

    /// Training forward pass: `x` `[B, 3, H, W]` (normalised image) -> one feature map per kept
    /// stage, `[B, C_i, H_i, W_i]` with `H_i = ceil`-style halvings of `H` (as PyTorch). Records
    /// the autograd graph of the trainable stages.
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        self.run(x, true)
    }

    /// Inference forward pass: as [`Backbone::forward`] with every weight detached, so no
    /// autograd graph is built and no im2col matrices are kept.
    pub fn forward_inference(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        self.run(&x.detach(), false)
    }
}
