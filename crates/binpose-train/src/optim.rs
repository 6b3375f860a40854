//! AdamW (decoupled weight decay, as `torch.optim.AdamW`) with parameter groups, a state that
//! can be saved and restored, and global-norm gradient clipping folded into the update.
//!
//! The moment estimates of all parameters live in two flat `f32` buffers allocated once;
//! on the CPU a step updates every parameter in place through a candle in-place op, so a step
//! allocates nothing per variable. Other devices take a slower host round trip.
//!
//! Per element, with `g` the gradient times the clipping scale, step count `t` of that
//! parameter and the group's learning rate `lr`:
//! `p -= lr * wd * p; m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2;
//! p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.

use std::cell::RefCell;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp2, Layout, Storage, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// AdamW hyper-parameters (PyTorch's defaults but the reference's weight decay 1e-4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdamWConfig {
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator term.
    pub eps: f64,
    /// Decoupled weight decay (the reference's `weight_decay`, 1e-4).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

/// A named group of variables sharing a base learning rate (e.g. `backbone` at
/// `lr_backbone`, `rest` at `lr`).
#[derive(Debug, Clone)]
pub struct ParamGroup {
    /// Group name.
    pub name: String,
    /// Base learning rate (multiplied by the schedule's factor at every step).
    pub lr: f64,
    /// The variables, with their state-dict names (unique across groups).
    pub vars: Vec<(String, Var)>,
}

#[derive(Debug, Clone)]
struct Param {
    name: String,
    var: Var,
    offset: usize,
    len: usize,
    step: u64,
    /// The moments as tensors beside the parameter, for the tensor-op update (any device
    /// but the CPU): made from the host buffers at the first such update, read back into them
    /// only by [`AdamW::state`].
    moments: Option<(Tensor, Tensor)>,
}

#[derive(Debug, Clone)]
struct Group {
    name: String,
    lr: f64,
    params: Vec<Param>,
}

/// The optimiser's saved state: per parameter its name, step count and moments.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimizerState {
    /// One entry per parameter, in the optimiser's order.
    pub params: Vec<ParamState>,
}

/// The state of one parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamState {
    /// State-dict name of the parameter.
    pub name: String,
    /// Shape of the parameter.
    pub shape: Vec<usize>,
    /// Updates applied so far.
    pub step: u64,
    /// First moment (`exp_avg`), flattened.
    pub exp_avg: Vec<f32>,
    /// Second moment (`exp_avg_sq`), flattened.
    pub exp_avg_sq: Vec<f32>,
}

/// What one [`AdamW::step`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Factor the gradients were multiplied by (1 when not clipped).
    pub clip_scale: f64,
    /// Parameters that had a gradient and were updated.
    pub updated: usize,
    /// Of those, the ones updated in place without any allocation (contiguous `f32` on the
    /// CPU); the others were updated with tensor ops where they are (a GPU: nothing crosses
    /// to the host).
    pub in_place: usize,
}

/// AdamW over parameter groups.
#[derive(Debug, Clone)]
pub struct AdamW {
    config: AdamWConfig,
    groups: Vec<Group>,
    exp_avg: Vec<f32>,
    exp_avg_sq: Vec<f32>,
    /// Update CPU parameters with the tensor ops too (the path of other devices; for tests).
    tensor_updates: bool,
}

impl AdamW {
    /// An optimiser over `groups`; every variable must be `f32` and appear once.
    pub fn new(groups: Vec<ParamGroup>, config: AdamWConfig) -> Result<Self> {
        let mut offset = 0;
        let mut seen = std::collections::HashSet::new();
        let mut out = Vec::with_capacity(groups.len());
        for g in groups {
            if !g.lr.is_finite() || g.lr < 0.0 {
                return Err(TrainError::Config(format!(
                    "group {}: learning rate {} must be finite and >= 0",
                    g.name, g.lr
                )));
            }
            let mut params = Vec::with_capacity(g.vars.len());
            for (name, var) in g.vars {
                if var.dtype() != DType::F32 {
                    return Err(TrainError::Config(format!(
                        "parameter {name} is {:?}; the optimiser trains f32 parameters",
                        var.dtype()
                    )));
                }
                if !seen.insert(name.clone()) {
                    return Err(TrainError::Config(format!(
                        "parameter {name} appears in two groups"
                    )));
                }
                let len = var.elem_count();
                params.push(Param {
                    name,
                    var,
                    offset,
                    len,
                    step: 0,
                    moments: None,
                });
                offset += len;
            }
            out.push(Group {
                name: g.name,
                lr: g.lr,
                params,
            });
        }
        Ok(Self {
            config,
            groups: out,
            exp_avg: vec![0.0; offset],
            exp_avg_sq: vec![0.0; offset],
            tensor_updates: false,
        })
    }

    /// Updates CPU parameters with the tensor-op update that other devices take (moments kept
    /// as tensors, no in-place op), so the CPU tests check that path.
    pub fn use_tensor_updates(&mut self, yes: bool) {
        self.tensor_updates = yes;
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.config
    }

    /// Number of trained scalars.
    pub fn num_params(&self) -> usize {
        self.exp_avg.len()
    }

    /// `(group name, base learning rate)` of every group.
    pub fn group_lrs(&self) -> Vec<(String, f64)> {
        self.groups.iter().map(|g| (g.name.clone(), g.lr)).collect()
    }

    /// Sets the base learning rate of group `name`.
    pub fn set_group_lr(&mut self, name: &str, lr: f64) -> Result<()> {
        let group = self
            .groups
            .iter_mut()
            .find(|g| g.name == name)
            .ok_or_else(|| TrainError::Config(format!("no parameter group {name}")))?;
        group.lr = lr;
        Ok(())
    }

    /// Every trained variable with its name, in the optimiser's order.
    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.groups
            .iter()
            .flat_map(|g| g.params.iter().map(|p| (p.name.as_str(), &p.var)))
    }

    /// Global L2 norm of the gradients of the trained variables (those without a gradient
    /// count as zero), as `torch.nn.utils.clip_grad_norm_` computes it.
    ///
    /// CPU gradients are summed on the host; others on their device (the model's one), then
    /// read back as one scalar per step (the only value the update reads back).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sum = 0.0f64;
        let mut on_device: Option<Tensor> = None;
        for (_, var) in self.vars() {
            if let Some(g) = grads.get(var.as_tensor()) {
                if g.device().is_cpu() {
                    sum += sum_of_squares(g)?;
                } else {
                    let s = g.to_dtype(DType::F32)?.sqr()?.sum_all()?;
                    on_device = Some(match on_device {
                        Some(acc) => (acc + s)?,
                        None => s,
                    });
                }
            }
        }
        if let Some(acc) = on_device {
            sum += f64::from(acc.to_scalar::<f32>()?);
        }
        Ok(sum.sqrt())
    }

    /// One update with learning rates `lr_factor * group.lr`, after scaling the gradients
    /// so that their global norm is at most `max_grad_norm` (`None` or 0: no clipping; the
    /// scale is `max_norm / (norm + 1e-6)` capped at 1, as PyTorch's). Parameters without a
    /// gradient are left alone (their step count does not advance), as PyTorch does.
    pub fn step(
        &mut self,
        grads: &GradStore,
        lr_factor: f64,
        max_grad_norm: Option<f64>,
    ) -> Result<StepStats> {
        let grad_norm = self.grad_norm(grads)?;
        if !grad_norm.is_finite() {
            return Err(TrainError::Config(format!(
                "gradient norm is not finite ({grad_norm})"
            )));
        }
        let clip_scale = match max_grad_norm {
            Some(max) if max > 0.0 => (max / (grad_norm + 1e-6)).min(1.0),
            _ => 1.0,
        };
        let cfg = self.config;
        let (mut updated, mut in_place) = (0, 0);
        for group in &mut self.groups {
            let lr = group.lr * lr_factor;
            for p in &mut group.params {
                let Some(grad) = grads.get(p.var.as_tensor()) else {
                    continue;
                };
                p.step += 1;
                let update = Update {
                    lr,
                    weight_decay: cfg.weight_decay,
                    beta1: cfg.beta1,
                    beta2: cfg.beta2,
                    eps: cfg.eps,
                    step: p.step,
                    grad_scale: clip_scale,
                };
                let range = p.offset..p.offset + p.len;
                let (Some(m), Some(v)) = (
                    self.exp_avg.get_mut(range.clone()),
                    self.exp_avg_sq.get_mut(range),
                ) else {
                    return Err(TrainError::OptimizerState(format!(
                        "{}: moment buffers too short",
                        p.name
                    )));
                };
                in_place += usize::from(apply_update(
                    &p.var,
                    grad,
                    (m, v),
                    &mut p.moments,
                    &update,
                    self.tensor_updates,
                )?);
                updated += 1;
            }
        }
        Ok(StepStats {
            grad_norm,
            clip_scale,
            updated,
            in_place,
        })
    }

    /// A copy of the state (names, shapes, step counts, moments); moments kept on a device
    /// are read back here (a checkpoint's only read of them).
    pub fn state(&self) -> Result<OptimizerState> {
        let host =
            |buf: &[f32], p: &Param| buf.get(p.offset..p.offset + p.len).map(<[f32]>::to_vec);
        let mut params = Vec::new();
        for p in self.groups.iter().flat_map(|g| g.params.iter()) {
            let (exp_avg, exp_avg_sq) = match &p.moments {
                Some((m, v)) => (
                    m.flatten_all()?.to_vec1::<f32>()?,
                    v.flatten_all()?.to_vec1::<f32>()?,
                ),
                None => (
                    host(&self.exp_avg, p).unwrap_or_default(),
                    host(&self.exp_avg_sq, p).unwrap_or_default(),
                ),
            };
            params.push(ParamState {
                name: p.name.clone(),
                shape: p.var.dims().to_vec(),
                step: p.step,
                exp_avg,
                exp_avg_sq,
            });
        }
        Ok(OptimizerState { params })
    }

    /// Restores a state saved by [`AdamW::state`]: every parameter must be present under its
    /// name with its shape (extra entries are an error too, so a state of another model is
    /// not half-applied).
    pub fn load_state(&mut self, state: &OptimizerState) -> Result<()> {
        let by_name: std::collections::HashMap<&str, &ParamState> =
            state.params.iter().map(|p| (p.name.as_str(), p)).collect();
        let total: usize = self.groups.iter().map(|g| g.params.len()).sum();
        if by_name.len() != state.params.len() || state.params.len() != total {
            return Err(TrainError::OptimizerState(format!(
                "state has {} entries, the optimiser {} parameters",
                state.params.len(),
                total
            )));
        }
        for p in self.groups.iter().flat_map(|g| g.params.iter()) {
            let s = by_name.get(p.name.as_str()).ok_or_else(|| {
                TrainError::OptimizerState(format!("no state for parameter {}", p.name))
            })?;
            if s.shape != p.var.dims() || s.exp_avg.len() != p.len || s.exp_avg_sq.len() != p.len {
                return Err(TrainError::OptimizerState(format!(
                    "parameter {}: state shape {:?}, parameter shape {:?}",
                    p.name,
                    s.shape,
                    p.var.dims()
                )));
            }
        }
        for p in self.groups.iter_mut().flat_map(|g| g.params.iter_mut()) {
            if let Some(s) = by_name.get(p.name.as_str()) {
                p.step = s.step;
                // Device moments are made again from the host buffers at the next update.
                p.moments = None;
                let range = p.offset..p.offset + p.len;
                if let Some(m) = self.exp_avg.get_mut(range.clone()) {
                    m.copy_from_slice(&s.exp_avg);
                }
                if let Some(v) = self.exp_avg_sq.get_mut(range) {
                    v.copy_from_slice(&s.exp_avg_sq);
                }
            }
        }
        Ok(())
    }
}

/// Scalars of one parameter's update.
#[derive(Debug, Clone, Copy)]
struct Update {
    lr: f64,
    weight_decay: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: u64,
    grad_scale: f64,
}

/// The f32 constants of one update.
struct UpdateConstants {
    decay: f32,
    step_size: f32,
    b1: f32,
    b2: f32,
    eps: f32,
    inv_bc2_sqrt: f32,
    scale: f32,
}

impl Update {
    fn constants(&self) -> UpdateConstants {
        let t = self.step.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        UpdateConstants {
            decay: (1.0 - self.lr * self.weight_decay) as f32,
            step_size: (self.lr / bc1) as f32,
            b1: self.beta1 as f32,
            b2: self.beta2 as f32,
            eps: self.eps as f32,
            inv_bc2_sqrt: (1.0 / bc2_sqrt) as f32,
            scale: self.grad_scale as f32,
        }
    }

    /// Updates `p`, `m`, `v` elementwise from `g`.
    fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let UpdateConstants {
            decay,
            step_size,
            b1,
            b2,
            eps,
            inv_bc2_sqrt,
            scale,
        } = self.constants();
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g = g * scale;
            *p *= decay;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step_size * *m / (v.sqrt() * inv_bc2_sqrt + eps);
        }
    }
}

/// The in-place CPU update of one parameter from its gradient.
struct InPlace<'a> {
    update: Update,
    moments: RefCell<(&'a mut [f32], &'a mut [f32])>,
}

impl InplaceOp2 for InPlace<'_> {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(
        &self,
        param: &mut CpuStorage,
        param_layout: &Layout,
        grad: &CpuStorage,
        grad_layout: &Layout,
    ) -> candle_core::Result<()> {
        let (CpuStorage::F32(p), CpuStorage::F32(g)) = (param, grad) else {
            return Err(candle_core::Error::Msg(
                "adamw: f32 storage expected".into(),
            ));
        };
        let (Some((p0, p1)), Some((g0, g1))) = (
            param_layout.contiguous_offsets(),
            grad_layout.contiguous_offsets(),
        ) else {
            return Err(candle_core::Error::Msg(
                "adamw: contiguous tensors expected".into(),
            ));
        };
        let (Some(p), Some(g)) = (p.get_mut(p0..p1), g.get(g0..g1)) else {
            return Err(candle_core::Error::Msg(
                "adamw: layout outside storage".into(),
            ));
        };
        let mut moments = self
            .moments
            .try_borrow_mut()
            .map_err(|_| candle_core::Error::Msg("adamw: moments in use".into()))?;
        let (m, v) = &mut *moments;
        if p.len() != g.len() || p.len() != m.len() || p.len() != v.len() {
            return Err(candle_core::Error::Msg("adamw: length mismatch".into()));
        }
        self.update.apply(p, g, m, v);
        Ok(())
    }
}

/// Updates one parameter; true when it was done in place.
fn apply_update(
    var: &Var,
    grad: &Tensor,
    (m, v): (&mut [f32], &mut [f32]),
    moments: &mut Option<(Tensor, Tensor)>,
    u: &Update,
    tensor_updates: bool,
) -> Result<bool> {
    let param = var.as_tensor();
    if grad.dims() != param.dims() {
        return Err(TrainError::OptimizerState(format!(
            "gradient shape {:?} differs from parameter shape {:?}",
            grad.dims(),
            param.dims()
        )));
    }
    let on_cpu = param.device().is_cpu() && grad.device().is_cpu();
    if on_cpu && !tensor_updates && grad.dtype() == DType::F32 && param.is_contiguous() {
        let grad = if grad.is_contiguous() {
            grad.clone()
        } else {
            grad.contiguous()?
        };
        let op = InPlace {
            update: *u,
            moments: RefCell::new((m, v)),
        };
        param.inplace_op2(&grad, &op)?;
        return Ok(true);
    }
    // Any other device or layout: the same update as tensor ops where the parameter is, the
    // moments kept beside it.
    let (m_t, v_t) = match moments.take() {
        Some(mv) => mv,
        None => (
            Tensor::from_slice(m, param.shape(), param.device())?,
            Tensor::from_slice(v, param.shape(), param.device())?,
        ),
    };
    let k = u.constants();
    // Detached throughout: a variable's gradient may still carry the graph it was computed
    // from (a convolution's weight gradient is itself a convolution of the activations), and
    // moments built on it would keep every step's activations alive.
    let g = grad
        .detach()
        .to_dtype(DType::F32)?
        .affine(f64::from(k.scale), 0.0)?;
    let m_t = (m_t.affine(f64::from(k.b1), 0.0)? + g.affine(f64::from(1.0 - k.b1), 0.0)?)?;
    let v_t = (v_t.affine(f64::from(k.b2), 0.0)? + g.sqr()?.affine(f64::from(1.0 - k.b2), 0.0)?)?;
    let denom = v_t
        .sqrt()?
        .affine(f64::from(k.inv_bc2_sqrt), f64::from(k.eps))?;
    let step = m_t.affine(f64::from(k.step_size), 0.0)?.div(&denom)?;
    let new = (param.detach().affine(f64::from(k.decay), 0.0)? - step)?;
    var.set(&new)?;
    *moments = Some((m_t.detach(), v_t.detach()));
    Ok(false)
}

/// Sum of squares of a tensor's elements in f64 (direct read for contiguous CPU f32).
fn sum_of_squares(t: &Tensor) -> Result<f64> {
    if t.device().is_cpu() && t.dtype() == DType::F32 {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(CpuStorage::F32(data)), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
        {
            if let Some(s) = data.get(a..b) {
                return Ok(s.iter().map(|&x| f64::from(x) * f64::from(x)).sum());
            }
        }
    }
    let s = t
        .to_dtype(DType::F64)?
        .sqr()?
        .sum_all()?
        .to_scalar::<f64>()?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn var(values: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(values, &Device::Cpu).unwrap()).unwrap()
    }

    /// PyTorch's AdamW, written out in f64 for one parameter.
    fn reference_adamw(
        p: &mut [f64],
        grads: &[Vec<f64>],
        lr: f64,
        cfg: AdamWConfig,
        scales: &[f64],
    ) {
        let mut m = vec![0.0; p.len()];
        let mut v = vec![0.0; p.len()];
        for (t, (g, s)) in grads.iter().zip(scales).enumerate() {
            let t = (t + 1) as i32;
            for i in 0..p.len() {
                let gi = g[i] * s;
                p[i] *= 1.0 - lr * cfg.weight_decay;
                m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * gi;
                v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * gi * gi;
                let bc1 = 1.0 - cfg.beta1.powi(t);
                let bc2 = 1.0 - cfg.beta2.powi(t);
                p[i] -= lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + cfg.eps);
            }
        }
    }

    #[test]
    fn matches_the_pytorch_update_in_place() {
        let cfg = AdamWConfig {
            weight_decay: 0.01,
            ..AdamWConfig::default()
        };
        let w = var(&[0.5, -1.0, 2.0]);
        let mut opt = AdamW::new(
            vec![ParamGroup {
                name: "rest".into(),
                lr: 0.1,
                vars: vec![("w".into(), w.clone())],
            }],
            cfg,
        )
        .unwrap();
        let targets = [1.0f32, 1.0, 1.0];
        let mut expected: Vec<f64> = vec![0.5, -1.0, 2.0];
        let mut grads_seen = Vec::new();
        for _ in 0..5 {
            // loss = sum (w - 1)^2 -> grad 2 (w - 1)
            let t = Tensor::new(&targets, &Device::Cpu).unwrap();
            let loss = (w.as_tensor() - t)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            let g: Vec<f64> = grads
                .get(w.as_tensor())
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .into_iter()
                .map(f64::from)
                .collect();
            grads_seen.push(g);
            let stats = opt.step(&grads, 1.0, None).unwrap();
            assert_eq!(stats.updated, 1);
            assert_eq!(stats.in_place, 1);
            assert_eq!(stats.clip_scale, 1.0);
        }
        reference_adamw(&mut expected, &grads_seen, 0.1, cfg, &[1.0; 5]);
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        for (g, e) in got.iter().zip(&expected) {
            assert!((f64::from(*g) - e).abs() < 1e-5, "{g} vs {e}");
        }
    }

    /// The tensor-op update (what a GPU runs) follows the in-place CPU update step for step,
    /// with clipping and weight decay, and its moments come back through `state`.
    #[test]
    fn tensor_updates_follow_the_in_place_update() {
        let cfg = AdamWConfig {
            weight_decay: 0.01,
            ..AdamWConfig::default()
        };
        let run = |tensor_updates: bool| {
            let a = var(&[0.5, -1.0, 2.0, 0.25]);
            let b = var(&[3.0, -0.5]);
            let mut opt = AdamW::new(
                vec![ParamGroup {
                    name: "rest".into(),
                    lr: 0.05,
                    vars: vec![("a".into(), a.clone()), ("b".into(), b.clone())],
                }],
                cfg,
            )
            .unwrap();
            opt.use_tensor_updates(tensor_updates);
            let mut norms = Vec::new();
            for k in 0..6 {
                let loss = ((a.as_tensor().sqr().unwrap().sum_all().unwrap() * (1.0 + k as f64))
                    .unwrap()
                    + b.as_tensor().powf(3.0).unwrap().sum_all().unwrap())
                .unwrap();
                let stats = opt.step(&loss.backward().unwrap(), 0.9, Some(2.0)).unwrap();
                assert_eq!(stats.updated, 2);
                assert_eq!(stats.in_place, if tensor_updates { 0 } else { 2 });
                norms.push((stats.grad_norm, stats.clip_scale));
            }
            // The moments kept between steps hold no graph (that would keep each step's
            // activations alive on a GPU).
            for p in opt.groups.iter().flat_map(|g| &g.params) {
                if let Some((m, v)) = &p.moments {
                    assert!(
                        !m.track_op() && !v.track_op(),
                        "{}: moments track a graph",
                        p.name
                    );
                }
            }
            assert_eq!(
                opt.groups
                    .iter()
                    .flat_map(|g| &g.params)
                    .filter(|p| p.moments.is_some())
                    .count(),
                if tensor_updates { 2 } else { 0 }
            );
            let values = [a, b].map(|v| v.as_tensor().to_vec1::<f32>().unwrap());
            (values, norms, opt.state().unwrap())
        };
        let (v_place, n_place, s_place) = run(false);
        let (v_tensor, n_tensor, s_tensor) = run(true);
        assert!(n_place.iter().any(|(_, c)| *c < 1.0), "the test clips");
        for ((na, ca), (nb, cb)) in n_place.iter().zip(&n_tensor) {
            assert!((na - nb).abs() < 1e-9 * na.max(1.0) && (ca - cb).abs() < 1e-9);
        }
        let close = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .all(|(p, q)| (p - q).abs() <= 1e-6 * p.abs().max(1.0))
        };
        for (x, y) in v_place.iter().zip(&v_tensor) {
            assert!(close(x, y), "{x:?} vs {y:?}");
        }
        for (x, y) in s_place.params.iter().zip(&s_tensor.params) {
            assert_eq!((x.step, &x.shape), (y.step, &y.shape));
            assert!(close(&x.exp_avg, &y.exp_avg) && close(&x.exp_avg_sq, &y.exp_avg_sq));
            assert!(x.exp_avg_sq.iter().all(|v| *v > 0.0));
        }
    }

    #[test]
    fn clipping_scales_by_the_global_norm() {
        let a = var(&[0.0, 0.0]);
        let b = var(&[0.0]);
        let mut opt = AdamW::new(
            vec![
                ParamGroup {
                    name: "backbone".into(),
                    lr: 1e-3,
                    vars: vec![("a".into(), a.clone())],
                },
                ParamGroup {
                    name: "rest".into(),
                    lr: 1e-2,
                    vars: vec![("b".into(), b.clone())],
                },
            ],
            AdamWConfig {
                weight_decay: 0.0,
                ..AdamWConfig::default()
            },
        )
        .unwrap();
        // loss = 3 a0 + 4 b0 -> gradient norm 5.
        let c = Tensor::new(&[3.0f32, 0.0], &Device::Cpu).unwrap();
        let loss = ((a.as_tensor() * c).unwrap().sum_all().unwrap()
            + (b.as_tensor() * 4.0).unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        assert!((opt.grad_norm(&grads).unwrap() - 5.0).abs() < 1e-9);
        let stats = opt.step(&grads, 0.5, Some(0.1)).unwrap();
        assert!((stats.clip_scale - 0.1 / (5.0 + 1e-6)).abs() < 1e-12);
        // First Adam step moves each parameter with a non-zero gradient by about lr.
        let a_now = a.as_tensor().to_vec1::<f32>().unwrap();
        let b_now = b.as_tensor().to_vec1::<f32>().unwrap();
        assert!((a_now[0] + 0.5e-3).abs() < 1e-6, "{a_now:?}");
        assert_eq!(a_now[1], 0.0);
        assert!((b_now[0] + 0.5e-2).abs() < 1e-6, "{b_now:?}");
    }

    #[test]
    fn state_round_trips_and_continues_identically() {
        let make = || {
            let w = var(&[0.3, -0.7, 1.1, 0.0]);
            let opt = AdamW::new(
                vec![ParamGroup {
                    name: "rest".into(),
                    lr: 0.05,
                    vars: vec![("w".into(), w.clone())],
                }],
                AdamWConfig::default(),
            )
            .unwrap();
            (w, opt)
        };
        let step = |w: &Var, opt: &mut AdamW| {
            let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap(), 1.0, Some(0.1)).unwrap();
        };
        let (w1, mut o1) = make();
        for _ in 0..3 {
            step(&w1, &mut o1);
        }
        let saved = o1.state().unwrap();
        let weights = w1.as_tensor().copy().unwrap();
        for _ in 0..2 {
            step(&w1, &mut o1);
        }
        let (w2, mut o2) = make();
        w2.set(&weights).unwrap();
        o2.load_state(&saved).unwrap();
        assert_eq!(o2.state().unwrap(), saved);
        for _ in 0..2 {
            step(&w2, &mut o2);
        }
        assert_eq!(
            w1.as_tensor().to_vec1::<f32>().unwrap(),
            w2.as_tensor().to_vec1::<f32>().unwrap()
        );
        let mut bad = saved.clone();
        bad.params[0].shape = vec![2, 2];
        assert!(o2.load_state(&bad).is_err());
        bad.params.clear();
        assert!(o2.load_state(&bad).is_err());
    }

    #[test]
    fn parameters_without_gradient_are_untouched() {
        let used = var(&[1.0]);
        let unused = var(&[2.0]);
        let mut opt = AdamW::new(
            vec![ParamGroup {
                name: "rest".into(),
                lr: 0.1,
                vars: vec![("u".into(), used.clone()), ("n".into(), unused.clone())],
            }],
            AdamWConfig::default(),
        )
        .unwrap();
        let loss = used.as_tensor().sum_all().unwrap();
        let stats = opt.step(&loss.backward().unwrap(), 1.0, None).unwrap();
        assert_eq!(stats.updated, 1);
        assert_eq!(unused.as_tensor().to_vec1::<f32>().unwrap(), vec![2.0]);
        assert_eq!(opt.state().unwrap().params[1].step, 0);
    }

    #[test]
    fn duplicate_or_non_f32_parameters_are_rejected() {
        let w = var(&[1.0]);
        let dup = AdamW::new(
            vec![ParamGroup {
                name: "g".into(),
                lr: 0.1,
                vars: vec![("w".into(), w.clone()), ("w".into(), w.clone())],
            }],
            AdamWConfig::default(),
        );
        assert!(dup.is_err());
        let f64_var = Var::from_tensor(&Tensor::new(&[1.0f64], &Device::Cpu).unwrap()).unwrap();
        let bad = AdamW::new(
            vec![ParamGroup {
                name: "g".into(),
                lr: 0.1,
                vars: vec![("x".into(), f64_var)],
            }],
            AdamWConfig::default(),
        );
        assert!(bad.is_err());
    }
}
