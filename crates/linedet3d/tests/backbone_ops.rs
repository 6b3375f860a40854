//! Outputs and gradients of the im2col convolution and the padded max-pool, against candle's
//! own ops (where those work: even sizes) and against central finite differences (any size).

#![allow(clippy::unwrap_used)]

use candle_core::{Device, Tensor, Var};
use linedet3d::ops::{conv2d, conv2d_fused, max_pool2d_3x3_s2_p1, ConvEpilogue};

fn values(n: usize, seed: f32) -> Vec<f32> {
    (0..n)
        .map(|i| ((i as f32 + seed) * 1.618_034).sin() * 0.9 + 0.05 * ((i % 7) as f32 - 3.0))
        .collect()
}

fn tensor(dims: &[usize], seed: f32) -> Tensor {
    let n = dims.iter().product();
    Tensor::from_vec(values(n, seed), dims, &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// `sum(y * r)` in f64, `r` a fixed weighting so every output element matters.
fn weighted_sum(y: &Tensor, r: &[f32]) -> f64 {
    let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    y.iter().zip(r).map(|(a, b)| *a as f64 * *b as f64).sum()
}

/// Central differences of `loss(inputs)` with respect to input `which`, at `probes` elements
/// spread over it, compared with `analytic`.
fn check_fd(
    inputs: &[Tensor],
    which: usize,
    analytic: &Tensor,
    loss: &dyn Fn(&[Tensor]) -> f64,
    step: f32,
    what: &str,
) {
    let base = inputs[which]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let analytic = analytic.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(base.len(), analytic.len(), "{what}: gradient size");
    let probes = 17.min(base.len());
    let stride = (base.len() / probes).max(1);
    let mut checked = 0;
    for idx in (0..base.len()).step_by(stride).chain([base.len() - 1]) {
        let eval = |delta: f32| {
            let mut v = base.clone();
            v[idx] += delta;
            let mut ins = inputs.to_vec();
            ins[which] = Tensor::from_vec(v, inputs[which].dims(), &Device::Cpu).unwrap();
            loss(&ins)
        };
        let numeric = (eval(step) - eval(-step)) / (2.0 * step as f64);
        let a = analytic[idx] as f64;
        let tol = 2e-3 + 1e-2 * numeric.abs().max(a.abs());
        assert!(
            (numeric - a).abs() <= tol,
            "{what}: element {idx}: analytic {a} vs numeric {numeric}"
        );
        checked += 1;
    }
    assert!(checked >= 2);
}

/// Gradients of `sum(conv(x, w, b) * r)` from our backward pass.
fn our_grads(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    s: usize,
    p: usize,
) -> (Tensor, Tensor, Tensor, Option<Tensor>) {
    let xv = Var::from_tensor(x).unwrap();
    let wv = Var::from_tensor(w).unwrap();
    let bv = b.map(|b| Var::from_tensor(b).unwrap());
    let y = conv2d(
        xv.as_tensor(),
        wv.as_tensor(),
        bv.as_ref().map(|b| b.as_tensor()),
        s,
        p,
    )
    .unwrap();
    let r = tensor(y.dims(), 0.5);
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gx = grads.get(xv.as_tensor()).expect("x grad").clone();
    let gw = grads.get(wv.as_tensor()).expect("w grad").clone();
    let gb = bv.map(|b| grads.get(b.as_tensor()).expect("bias grad").clone());
    (y, gx, gw, gb)
}

#[test]
fn conv_matches_candle_forward_and_backward_on_even_sizes() {
    // (batch, cin, cout, h, w, k, stride, pad)
    let cases = [
        (2, 3, 4, 8, 6, 3, 1, 1),
        (2, 3, 5, 8, 10, 3, 2, 1),
        (1, 3, 4, 12, 8, 7, 2, 3),
        (2, 4, 6, 6, 8, 1, 1, 0),
        (2, 4, 6, 6, 8, 1, 2, 0),
    ];
    for (bn, ci, co, h, w, k, s, p) in cases {
        let what = format!("b{bn} {ci}->{co} {h}x{w} k{k} s{s} p{p}");
        let x = tensor(&[bn, ci, h, w], 0.1);
        let wt = tensor(&[co, ci, k, k], 2.3);
        let (y, gx, gw, _) = our_grads(&x, &wt, None, s, p);
        let xv = Var::from_tensor(&x).unwrap();
        let wv = Var::from_tensor(&wt).unwrap();
        let yc = xv.as_tensor().conv2d(wv.as_tensor(), p, s, 1, 1).unwrap();
        assert!(
            max_abs_diff(&y, &yc) < 1e-4,
            "{what}: forward differs by {}",
            max_abs_diff(&y, &yc)
        );
        let r = tensor(yc.dims(), 0.5);
        let grads = (&yc * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gxc = grads.get(xv.as_tensor()).unwrap();
        let gwc = grads.get(wv.as_tensor()).unwrap();
        assert!(
            max_abs_diff(&gx, gxc) < 1e-4,
            "{what}: dx differs by {}",
            max_abs_diff(&gx, gxc)
        );
        assert!(
            max_abs_diff(&gw, gwc) < 1e-3,
            "{what}: dw differs by {}",
            max_abs_diff(&gw, gwc)
        );
    }
}

#[test]
fn conv_gradients_match_finite_differences_on_odd_and_mixed_parity_sizes() {
    // Stride 2 with H odd and W even (and the reverse) breaks candle's conv backward.
    let cases = [
        (2, 3, 4, 7, 6, 3, 2, 1),
        (1, 2, 3, 6, 9, 3, 2, 1),
        (2, 3, 2, 9, 7, 7, 2, 3),
        (1, 3, 4, 5, 5, 3, 1, 1),
        (2, 3, 4, 5, 8, 1, 2, 0),
        (1, 3, 4, 5, 7, 1, 1, 0),
    ];
    for (bn, ci, co, h, w, k, s, p) in cases {
        let what = format!("b{bn} {ci}->{co} {h}x{w} k{k} s{s} p{p}");
        let x = tensor(&[bn, ci, h, w], 0.3);
        let wt = tensor(&[co, ci, k, k], 1.7);
        let b = tensor(&[co], 4.2);
        let (y, gx, gw, gb) = our_grads(&x, &wt, Some(&b), s, p);
        assert_eq!(
            y.dims(),
            &[bn, co, (h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1]
        );
        let r = tensor(y.dims(), 0.5)
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let loss = |ins: &[Tensor]| {
            weighted_sum(&conv2d(&ins[0], &ins[1], Some(&ins[2]), s, p).unwrap(), &r)
        };
        let ins = [x, wt, b];
        check_fd(&ins, 0, &gx, &loss, 1e-2, &format!("{what} dx"));
        check_fd(&ins, 1, &gw, &loss, 1e-2, &format!("{what} dw"));
        check_fd(&ins, 2, &gb.unwrap(), &loss, 1e-2, &format!("{what} dbias"));
    }
}

#[test]
fn fused_epilogue_equals_unfused_ops_with_gradients() {
    for (h, w, k, s, p) in [(7, 6, 3, 2, 1), (6, 5, 1, 1, 0), (5, 8, 1, 2, 0)] {
        let x = tensor(&[2, 3, h, w], 0.9);
        let wt = tensor(&[4, 3, k, k], 0.2);
        let scale: Vec<f32> = vec![0.5, -1.25, 2.0, 0.75];
        let shift: Vec<f32> = vec![0.1, -0.2, 0.05, 0.3];
        let epi = ConvEpilogue {
            scale: Some(scale.clone()),
            shift: Some(shift.clone()),
            relu: true,
        };
        let plain = conv2d(&x, &wt, None, s, p).unwrap();
        let res = tensor(plain.dims(), 3.3);
        let st = Tensor::new(scale.as_slice(), &Device::Cpu)
            .unwrap()
            .reshape((1, 4, 1, 1))
            .unwrap();
        let sh = Tensor::new(shift.as_slice(), &Device::Cpu)
            .unwrap()
            .reshape((1, 4, 1, 1))
            .unwrap();
        let unfused = |x: &Tensor, wt: &Tensor, res: &Tensor| {
            conv2d(x, wt, None, s, p)
                .unwrap()
                .broadcast_mul(&st)
                .unwrap()
                .broadcast_add(&sh)
                .unwrap()
                .add(res)
                .unwrap()
                .relu()
                .unwrap()
        };
        let fused = conv2d_fused(&x, &wt, Some(&res), s, p, &epi).unwrap();
        assert!(max_abs_diff(&fused, &unfused(&x, &wt, &res)) < 1e-5);
        assert!(
            fused
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .contains(&0.0),
            "ReLU clipped nothing"
        );

        let vars: Vec<Var> = [&x, &wt, &res]
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let r = tensor(fused.dims(), 0.5);
        let g1 = (conv2d_fused(
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            Some(vars[2].as_tensor()),
            s,
            p,
            &epi,
        )
        .unwrap()
            * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (unfused(
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            vars[2].as_tensor(),
        ) * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (i, v) in vars.iter().enumerate() {
            let a = g1.get(v.as_tensor()).expect("fused grad");
            let b = g2.get(v.as_tensor()).expect("unfused grad");
            assert!(
                max_abs_diff(a, b) < 1e-4,
                "input {i} k{k} s{s}: {}",
                max_abs_diff(a, b)
            );
        }
    }
}

#[test]
fn conv_skips_gradients_of_constants_and_rejects_bad_shapes() {
    let x = tensor(&[1, 3, 5, 5], 0.1);
    let w = Var::from_tensor(&tensor(&[2, 3, 3, 3], 0.2)).unwrap();
    let y = conv2d(&x, w.as_tensor(), None, 1, 1).unwrap();
    let grads = y.sum_all().unwrap().backward().unwrap();
    assert!(grads.get(&x).is_none());
    assert!(grads.get(w.as_tensor()).is_some());
    // Nothing tracked: no graph.
    assert!(!conv2d(&x, &w.as_tensor().detach(), None, 1, 1)
        .unwrap()
        .track_op());
    assert!(conv2d(&x, &tensor(&[2, 4, 3, 3], 0.0), None, 1, 1).is_err());
    assert!(conv2d(&x, &tensor(&[2, 3, 7, 7], 0.0), None, 1, 0).is_err());
    assert!(conv2d(&x, w.as_tensor(), Some(&tensor(&[3], 0.0)), 1, 1).is_err());
    let bad = ConvEpilogue {
        scale: Some(vec![1.0; 3]),
        shift: None,
        relu: false,
    };
    assert!(conv2d_fused(&x, w.as_tensor(), None, 1, 1, &bad).is_err());
}

/// PyTorch's max_pool2d(3, 2, 1) written with candle ops: pad with -inf, take the 9 shifted
/// strided views and their elementwise maximum.
fn reference_pool(x: &Tensor) -> Tensor {
    let (b, c, h, w) = x.dims4().unwrap();
    let ninf = |dims: (usize, usize, usize, usize)| {
        Tensor::full(f32::NEG_INFINITY, dims, &Device::Cpu).unwrap()
    };
    let xp = Tensor::cat(&[&ninf((b, c, 1, w)), x, &ninf((b, c, 1, w))], 2).unwrap();
    let xp = Tensor::cat(&[&ninf((b, c, h + 2, 1)), &xp, &ninf((b, c, h + 2, 1))], 3).unwrap();
    let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    let mut out: Option<Tensor> = None;
    for ki in 0..3 {
        for kj in 0..3 {
            let rows: Vec<u32> = (0..ho).map(|o| (2 * o + ki) as u32).collect();
            let cols: Vec<u32> = (0..wo).map(|o| (2 * o + kj) as u32).collect();
            let v = xp
                .index_select(&Tensor::new(rows.as_slice(), &Device::Cpu).unwrap(), 2)
                .unwrap()
                .index_select(&Tensor::new(cols.as_slice(), &Device::Cpu).unwrap(), 3)
                .unwrap();
            out = Some(match out {
                None => v,
                Some(o) => o.maximum(&v).unwrap(),
            });
        }
    }
    out.unwrap()
}

#[test]
fn max_pool_matches_reference_and_finite_differences() {
    for (h, w) in [(8, 8), (7, 6), (5, 9), (1, 4), (2, 3)] {
        let x = tensor(&[2, 3, h, w], 0.7);
        let y = max_pool2d_3x3_s2_p1(&x).unwrap();
        assert_eq!(y.dims(), &[2, 3, (h - 1) / 2 + 1, (w - 1) / 2 + 1]);
        assert_eq!(max_abs_diff(&y, &reference_pool(&x)), 0.0, "{h}x{w}");

        let xv = Var::from_tensor(&x).unwrap();
        let r = tensor(y.dims(), 0.5);
        let grads = (max_pool2d_3x3_s2_p1(xv.as_tensor()).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gx = grads.get(xv.as_tensor()).expect("pool grad");
        let rv = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let loss = |ins: &[Tensor]| weighted_sum(&max_pool2d_3x3_s2_p1(&ins[0]).unwrap(), &rv);
        // Distinct values at least ~1e-3 apart would be needed for a larger step; 1e-4 keeps the
        // argmax fixed for these inputs.
        check_fd(
            std::slice::from_ref(&x),
            0,
            gx,
            &loss,
            1e-4,
            &format!("pool {h}x{w}"),
        );
        // Gradient mass is conserved: every output sends its gradient to exactly one input.
        let total: f32 = gx.sum_all().unwrap().to_scalar().unwrap();
        let want: f32 = r.sum_all().unwrap().to_scalar().unwrap();
        assert!((total - want).abs() < 1e-4);
    }
}

#[test]
fn max_pool_ties_go_to_the_first_maximum() {
    let x = Var::from_tensor(
        &Tensor::ones((1, 1, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap(),
    )
    .unwrap();
    let y = max_pool2d_3x3_s2_p1(x.as_tensor()).unwrap();
    assert_eq!(y.dims(), &[1, 1, 2, 2]);
    let g = y.sum_all().unwrap().backward().unwrap();
    let g = g
        .get(x.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // Windows start at (-1,-1), (-1,1), (1,-1), (1,1): first valid elements 0, 1, 3, 4.
    assert_eq!(g, vec![1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
}

/// Output and every gradient of a fused convolution (scale, shift, residual, ReLU) run inside
/// a rayon pool of `threads` threads; `train` tracks the weight (its gradient is computed),
/// otherwise only `x` and the residual are tracked.
fn fused_run_in_pool(
    threads: usize,
    x: &Tensor,
    wt: &Tensor,
    (s, p): (usize, usize),
    train: bool,
) -> Vec<Vec<f32>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let c_out = wt.dim(0).unwrap();
        let epi = ConvEpilogue {
            scale: Some((0..c_out).map(|c| 0.5 + 0.25 * c as f32).collect()),
            shift: Some((0..c_out).map(|c| 0.1 * c as f32 - 0.2).collect()),
            relu: true,
        };
        let xv = Var::from_tensor(x).unwrap();
        let wv = Var::from_tensor(wt).unwrap();
        let w_in = if train {
            wv.as_tensor().clone()
        } else {
            wv.as_tensor().detach()
        };
        let shape = conv2d(x, wt, None, s, p).unwrap().dims().to_vec();
        let rv = Var::from_tensor(&tensor(&shape, 2.7)).unwrap();
        let y = conv2d_fused(xv.as_tensor(), &w_in, Some(rv.as_tensor()), s, p, &epi).unwrap();
        let r = tensor(&shape, 0.4);
        let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut out = vec![
            flat(&y),
            flat(grads.get(xv.as_tensor()).unwrap()),
            flat(grads.get(rv.as_tensor()).unwrap()),
        ];
        if train {
            out.push(flat(grads.get(wv.as_tensor()).unwrap()));
        } else {
            assert!(grads.get(wv.as_tensor()).is_none());
        }
        out
    })
}

#[test]
fn thread_split_matches_one_thread() {
    // (batch, Cin, H, W, Cout, k, stride, pad): batches below, equal to and above the thread
    // counts, odd sizes, stride 2, 1x1 (direct product) and images large enough to be cut into
    // several row bands per image.
    let cases = [
        (1, 3, 9, 7, 4, 3, 1, 1),
        (1, 8, 70, 61, 5, 3, 1, 1),
        (3, 8, 41, 67, 6, 3, 2, 1),
        (1, 6, 13, 11, 7, 1, 1, 0),
        (5, 4, 9, 10, 3, 1, 2, 0),
        (2, 3, 17, 15, 4, 7, 2, 3),
    ];
    for (b, ci, h, w, co, k, s, p) in cases {
        let x = tensor(&[b, ci, h, w], 0.3);
        let wt = tensor(&[co, ci, k, k], 1.1);
        let close = |a: &[Vec<f32>], m: &[Vec<f32>], what: &str| {
            for (i, (a, m)) in a.iter().zip(m).enumerate() {
                assert_eq!(a.len(), m.len());
                let scale = a.iter().fold(1.0f32, |acc, v| acc.max(v.abs()));
                let diff = a
                    .iter()
                    .zip(m)
                    .fold(0.0f32, |acc, (u, v)| acc.max((u - v).abs()));
                assert!(
                    diff <= 1e-5 * scale,
                    "case {:?} {what} output {i}: diff {diff} (scale {scale})",
                    (b, ci, h, w, co, k, s, p)
                );
            }
        };
        // Outputs (cut into row bands when the image is large) against candle's own
        // convolution followed by the same epilogue as separate ops.
        let one_train = fused_run_in_pool(1, &x, &wt, (s, p), true);
        let one_frozen = fused_run_in_pool(1, &x, &wt, (s, p), false);
        let reference = {
            let c_out = wt.dim(0).unwrap();
            let col = |f: &dyn Fn(usize) -> f32| {
                let v: Vec<f32> = (0..c_out).map(f).collect();
                Tensor::from_vec(v, (1, c_out, 1, 1), &Device::Cpu).unwrap()
            };
            let y = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let res = tensor(y.dims(), 2.7);
            y.broadcast_mul(&col(&|c| 0.5 + 0.25 * c as f32))
                .unwrap()
                .broadcast_add(&col(&|c| 0.1 * c as f32 - 0.2))
                .unwrap()
                .add(&res)
                .unwrap()
                .relu()
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        close(
            std::slice::from_ref(&reference),
            &one_train[..1],
            "trained weight vs candle",
        );
        close(&[reference], &one_frozen[..1], "frozen weight vs candle");
        close(&one_train[..3], &one_frozen, "trained vs frozen weight");
        for train in [true, false] {
            let one = if train { &one_train } else { &one_frozen };
            for threads in [2, 3] {
                let many = fused_run_in_pool(threads, &x, &wt, (s, p), train);
                close(one, &many, &format!("train {train}, {threads} threads"));
            }
        }
    }
}

/// The Winograd path of inference (3x3 stride-1 convolutions of 64+ channels) against the
/// training path (im2col) on a ResNet-50 body: per-call transformed weights, then weights
/// prepared once, both within rounding of the im2col result; and the Winograd op alone, with
/// a residual, against `conv2d_fused`.
#[test]
fn winograd_inference_matches_the_training_path() {
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};
    use linedet3d::backbone::{Backbone, BackboneConfig, ResNetKind};
    use linedet3d::ops::{conv3x3_winograd, winograd_pays, WinogradWeights};

    let cfg = BackboneConfig {
        norm: linedet3d::backbone::BackboneNorm::Frozen,
        kind: ResNetKind::ResNet50,
        base_width: 64,
        num_stages: 2,
        train_from_stage: 0,
    };
    // layer1's 3x3 convolutions run at 64 channels, 53 x 65 (odd sizes, partial tiles), on
    // the Winograd path with and without prepared weights.
    assert!(winograd_pays(64, 64, 53, 65, false));
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let bb = Backbone::new(&cfg, vb).unwrap();
    let x = tensor(&[1, 3, 210, 259], 0.3);
    let train = bb.forward(&x).unwrap();
    let per_call = bb.forward_inference(&x).unwrap();
    bb.prepare_inference().unwrap();
    let prepared = bb.forward_inference(&x).unwrap();
    for ((t, a), b) in train.iter().zip(&per_call).zip(&prepared) {
        let scale = max_abs_diff(t, &t.zeros_like().unwrap());
        assert!(scale > 0.0);
        for (what, y) in [("per call", a), ("prepared", b)] {
            let d = max_abs_diff(&t.detach(), y);
            assert!(d <= 1e-4 * scale, "{what}: max diff {d} at scale {scale}");
        }
    }

    // The op alone: scale folded into the weights, shift, residual and ReLU after.
    let (ci, co, h, w) = (5, 7, 9, 14);
    let x = tensor(&[2, ci, h, w], 1.0);
    let wt = tensor(&[co, ci, 3, 3], 2.0);
    let res = tensor(&[2, co, h, w], 3.0);
    let scale = values(co, 4.0);
    let shift = values(co, 5.0);
    let epi = ConvEpilogue {
        scale: Some(scale.clone()),
        shift: Some(shift.clone()),
        relu: true,
    };
    let want = conv2d_fused(&x, &wt, Some(&res), 1, 1, &epi).unwrap();
    let ww = WinogradWeights::from_tensor(&wt, Some(&scale)).unwrap();
    let got = conv3x3_winograd(&x, &ww, Some(&shift), Some(&res), true).unwrap();
    assert!(max_abs_diff(&want, &got) < 1e-4);
    // Mismatched inputs are errors, not panics.
    assert!(conv3x3_winograd(&tensor(&[1, ci + 1, h, w], 1.0), &ww, None, None, false).is_err());
    assert!(WinogradWeights::from_tensor(&tensor(&[co, ci, 1, 1], 1.0), None).is_err());
}
