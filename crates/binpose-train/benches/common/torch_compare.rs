// Shared body of the `torch_compare` benches (included, not a bench target of its own).

use std::collections::BTreeMap;
use std::io::BufRead;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use binpose_train::{AdamW, AdamWConfig, ParamGroup};
use candle_nn::{VarBuilder, VarMap};
use hungarian_loss::{LossConfig, SetCriterion, Target};
use linedet3d::parallel::sharded_backward;
use linedet3d::{param_groups, Detector, DropoutRng, LetrConfig, LetrOutput};

/// Gradient-norm clip of the training loop (the reference's `clip_max_norm`).
const CLIP_MAX_NORM: f64 = 0.1;

struct TrainCase {
    model: Detector,
    vars: Vec<Var>,
    opt: AdamW,
    criterion: SetCriterion,
    x: Tensor,
    targets: Vec<Target>,
    queries: usize,
}

enum Case {
    Train(Box<TrainCase>),
    Infer(Box<(Detector, Tensor)>),
}

fn input(cfg: &LetrConfig, batch: usize) -> Tensor {
    Tensor::randn(
        0f32,
        1.0,
        (batch, 3, cfg.input_height, cfg.input_width),
        &Device::Cpu,
    )
    .unwrap()
}

fn outputs(out: &LetrOutput) -> Vec<(Tensor, Tensor)> {
    let mut v = vec![(out.pred_logits.clone(), out.pred_lines.clone())];
    v.extend(
        out.aux
            .iter()
            .map(|a| (a.pred_logits.clone(), a.pred_lines.clone())),
    );
    v
}

fn build(name: &str) -> Case {
    let (cfg, batch, train) = match name {
        "train-cpu-b16" => (LetrConfig::cpu(), 16, true),
        "train-cpu-b8" => (LetrConfig::cpu(), 8, true),
        "infer-cpu-b1" => (LetrConfig::cpu(), 1, false),
        "infer-paper-b1" => (LetrConfig::paper(), 1, false),
        "train-paper-b1" => (LetrConfig::paper(), 1, true),
        other => panic!("unknown case {other}"),
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = Detector::new(&cfg, 1, &DropoutRng::new(1), vb).unwrap();
    let x = input(&cfg, batch);
    if !train {
        // As a loaded model (`Detector::load`): the weights are final.
        model.prepare_inference().unwrap();
        return Case::Infer(Box::new((model, x)));
    }
    let groups = param_groups(&vm, &cfg, 1).unwrap();
    let named: Vec<(String, Var)> = groups
        .backbone
        .iter()
        .chain(&groups.rest)
        .cloned()
        .collect();
    let vars: Vec<Var> = named.iter().map(|(_, v)| v.clone()).collect();
    // The trainer's optimiser (binpose-train): in place, gradient clipping folded into the
    // step; one learning rate for every parameter, as the PyTorch side.
    let opt = AdamW::new(
        vec![ParamGroup {
            name: "all".into(),
            lr: 1e-4,
            vars: named,
        }],
        AdamWConfig {
            weight_decay: 1e-4,
            ..AdamWConfig::default()
        },
    )
    .unwrap();
    let targets = Target::placeholder_batch(batch);
    Case::Train(Box::new(TrainCase {
        model,
        vars,
        opt,
        criterion: SetCriterion::new(LossConfig::default()).unwrap(),
        x,
        targets,
        queries: cfg.num_queries,
    }))
}

/// One step; returns the wall time of each phase in ms.
fn step(case: &mut Case) -> Vec<(&'static str, f64)> {
    match case {
        Case::Infer(mx) => {
            let (model, x) = &**mx;
            let t = Instant::now();
            let out = model.infer(x).unwrap();
            // Read the result so every lazy piece of work is done.
            let _ = out.pred_lines.to_vec3::<f32>().unwrap();
            vec![("infer", t.elapsed().as_secs_f64() * 1e3)]
        }
        Case::Train(c) => {
            // The batch split into one shard per rayon thread, each shard's forward, loss
            // and backward on its own worker (linedet3d::parallel); forward and loss are
            // inside the timed backward phase then, reported as `sharded`.
            let shards = std::env::var("BINPOSE_SHARDS")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(rayon::current_num_threads);
            let t0 = Instant::now();
            let (grads, t1, t2) = if shards > 1 {
                let q = c.queries;
                let (g, _) = sharded_backward(&c.x, shards, &c.vars, |xs, r| {
                    let out = c.model.forward(xs, true)?;
                    let scale = c.criterion.shard_scale(&c.targets[r.clone()], &c.targets, q);
                    let loss = c
                        .criterion
                        .compute_shard(&outputs(&out), &c.targets[r], scale)
                        .map_err(|e| linedet3d::LinedetError::Config(e.to_string()))?;
                    Ok((loss.total, ()))
                })
                .unwrap();
                (g, t0, t0)
            } else {
                let out = c.model.forward(&c.x, true).unwrap();
                let t1 = Instant::now();
                let loss = c.criterion.compute(&outputs(&out), &c.targets).unwrap();
                let t2 = Instant::now();
                (loss.total.backward().unwrap(), t1, t2)
            };
            let t3 = Instant::now();
            // Clipping to total norm CLIP_MAX_NORM folded into the AdamW step (`clip` is 0,
            // `adamw` both).
            let t4 = t3;
            c.opt.step(&grads, 1.0, Some(CLIP_MAX_NORM)).unwrap();
            let t5 = Instant::now();
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            vec![
                ("forward", ms(t0, t1)),
                ("loss", ms(t1, t2)),
                ("backward", ms(t2, t3)),
                ("clip", ms(t3, t4)),
                ("adamw", ms(t4, t5)),
            ]
        }
    }
}

fn write_bundle(dir: &std::path::Path) {
    std::fs::create_dir_all(dir).unwrap();
    let cfg = LetrConfig::cpu();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    Detector::new(&cfg, 1, &DropoutRng::new(1), vb).unwrap();
    linedet3d::checkpoint::save_safetensors(&vm, &dir.join("model.safetensors")).unwrap();
    let card = serde_json::json!({
        "format": "binpose-model/1",
        "stage": 1,
        "config": cfg,
        "normalization": {"mean_mm": [0.0, 0.0, 1000.0], "std_mm": [300.0, 250.0, 400.0]},
        "training": "random initialisation (timing only)",
    });
    std::fs::write(
        dir.join("model.json"),
        serde_json::to_string_pretty(&card).unwrap(),
    )
    .unwrap();
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut cases: BTreeMap<String, Case> = BTreeMap::new();
    println!(
        "{{\"ready\": true, \"threads\": {}}}",
        candle_core::utils::get_num_threads()
    );
    for line in std::io::stdin().lock().lines() {
        let line = line.unwrap();
        let parts: Vec<&str> = line.split_whitespace().collect();
        // `bundle DIR`: writes a random-init CPU-preset model bundle (`model.safetensors` and
        // `model.json`, the format of `binpose predict --model`) for end-to-end timing.
        if let ["bundle", dir] = parts[..] {
            write_bundle(std::path::Path::new(dir));
            println!("{{\"bundle\": \"{dir}\"}}");
            continue;
        }
        // `cargo bench` passes `--bench`; only `CASE ITERS` lines are commands.
        let [name, iters] = parts[..] else { continue };
        let iters: usize = iters.parse().unwrap();
        let case = cases.entry(name.to_string()).or_insert_with(|| {
            let mut c = build(name);
            step(&mut c);
            c
        });
        step(case);
        let mut total = Vec::with_capacity(iters);
        let mut phases: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for _ in 0..iters {
            let t = Instant::now();
            let p = step(case);
            total.push(t.elapsed().as_secs_f64() * 1e3);
            for (k, v) in p {
                phases.entry(k).or_default().push(v);
            }
        }
        let phases: Vec<String> = phases
            .iter_mut()
            .map(|(k, v)| format!("\"{k}\": {:.3}", median(v)))
            .collect();
        let ms: Vec<String> = total.iter().map(|t| format!("{t:.3}")).collect();
        println!(
            "{{\"case\": \"{name}\", \"ms\": [{}], \"phases_ms\": {{{}}}}}",
            ms.join(", "),
            phases.join(", ")
        );
    }
}
