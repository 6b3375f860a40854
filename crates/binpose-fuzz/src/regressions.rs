//! The committed regression cases (`fixtures/fuzz/regressions`): every class of failure the
//! hostile-input issue listed and every failure the fuzzer has found, built from the seeds so
//! that they are small and reviewable. `--make-seeds` writes them; every fuzz run replays them.

use std::collections::BTreeMap;

use anyhow::Result;
use bin_cloud::StructuredCloud;
use serde_json::Value;

use crate::case::{Case, Expect, StdoutKind};
use crate::gen::{find, finish, fmt, spec, Seeds};

/// `predict {dir}/SCAN --model MODEL --bin-height H [--bin-top L W] --json {dir}/out.json`.
fn predict_args(scan: &str, model: &str, h: f64, top: Option<[f64; 2]>) -> Vec<String> {
    let mut a = vec![
        "predict".to_string(),
        format!("{{dir}}/{scan}"),
        "--model".into(),
        model.into(),
        format!("--bin-height={}", fmt(h)),
    ];
    if let Some([l, w]) = top {
        a.extend(["--bin-top".into(), fmt(l), fmt(w)]);
    }
    a.extend(["--json".into(), "{dir}/out.json".into()]);
    a
}

/// A case on the seed scan (`scan.exr` from the seeds) with the given arguments.
fn on_seed_scan(target: &str, why: &str, args: Vec<String>, expect: Expect) -> Case {
    let mut s = spec(target, why.into(), args, expect);
    s.seed_files.insert("scan.exr".into(), "scan.exr".into());
    finish(s, vec!["out.json".into()], BTreeMap::new())
}

/// A case with one mutated input file and the seed scan where it needs one.
fn with_file(
    target: &str,
    why: &str,
    name: &str,
    bytes: Vec<u8>,
    expect: Expect,
    seeds: &Seeds,
) -> Case {
    let args = predict_args(name, "{model}", seeds.bin_height, Some(seeds.bin_top));
    finish(
        spec(target, why.into(), args, expect),
        vec!["out.json".into()],
        BTreeMap::from([(name.to_string(), bytes)]),
    )
}

/// A case with a mutated model card (weights from the model).
fn with_card(why: &str, edit: impl FnOnce(&mut Value), expect: Expect, seeds: &Seeds) -> Case {
    let mut card = seeds.card.clone();
    edit(&mut card);
    let args = predict_args("scan.exr", "{dir}", seeds.bin_height, None);
    let mut s = spec("card", why.into(), args, expect);
    s.seed_files.insert("scan.exr".into(), "scan.exr".into());
    s.model_files.push("model.safetensors".into());
    finish(
        s,
        vec!["out.json".into()],
        BTreeMap::from([("model.json".to_string(), card.to_string().into_bytes())]),
    )
}

fn ply_with_header(seeds: &Seeds, edit: impl FnOnce(&mut Vec<String>)) -> Vec<u8> {
    let b = &seeds.ply_binary;
    let end = find(b, b"end_header\n", 0)
        .map(|i| i + "end_header\n".len())
        .unwrap_or(0);
    let mut lines: Vec<String> = String::from_utf8_lossy(&b[..end])
        .lines()
        .map(str::to_string)
        .collect();
    edit(&mut lines);
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    out.extend_from_slice(&b[end..]);
    out
}

fn exr_of(cloud: &StructuredCloud) -> Result<Vec<u8>> {
    let tmp = tempfile::tempdir()?;
    let p = tmp.path().join("c.exr");
    bin_cloud::write_exr(&p, cloud, &Default::default())?;
    Ok(std::fs::read(p)?)
}

fn exr_channel_byte(seeds: &Seeds, byte: u8) -> Vec<u8> {
    let mut b = seeds.exr.clone();
    crate::gen::channel_name_byte(&mut b, byte);
    b
}

/// Every regression case, by folder name.
pub fn regression_cases(seeds: &Seeds) -> Result<Vec<(String, Case)>> {
    let (h, top) = (seeds.bin_height, seeds.bin_top);
    let mut out: Vec<(String, Case)> = Vec::new();
    let mut add = |name: &str, c: Case| out.push((name.to_string(), c));

    // sizes from the user
    for (name, t) in [
        ("args-top-1e20", 1e20),
        ("args-top-1e10", 1e10),
        ("args-top-1e9", 1e9),
        ("args-top-1e-300", 1e-300),
        ("args-top-1e300", 1e300),
    ] {
        add(
            name,
            on_seed_scan(
                "args",
                &format!("--bin-top {t:e} {t:e}"),
                predict_args("scan.exr", "{model}", 200.0, Some([t, t])),
                Expect::Failure,
            ),
        );
    }
    add(
        "args-height-1e300",
        on_seed_scan(
            "args",
            "--bin-height 1e300",
            predict_args("scan.exr", "{model}", 1e300, None),
            Expect::Failure,
        ),
    );

    // model cards
    let cfg = |k: &'static str, v: Value| move |c: &mut Value| c["config"][k] = v;
    add(
        "card-input-width-2",
        with_card(
            "input_width 2",
            cfg("input_width", 2.into()),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-input-width-1e9",
        with_card(
            "input_width 1e9",
            cfg("input_width", 1_000_000_000u64.into()),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-hidden-dim-1e6",
        with_card(
            "hidden_dim 1e6",
            cfg("hidden_dim", 1_000_000u64.into()),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-ffn-1e9",
        with_card(
            "dim_feedforward 1e9",
            cfg("dim_feedforward", 1_000_000_000u64.into()),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-enc-layers-0",
        with_card(
            "enc_layers 0",
            cfg("enc_layers", 0.into()),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-nheads-64",
        with_card(
            "nheads 64 (the same weights split into other heads)",
            cfg("nheads", 64.into()),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-input-2048x1536",
        with_card(
            "input 2048 x 1536",
            |c| {
                c["config"]["input_width"] = 2048.into();
                c["config"]["input_height"] = 1536.into();
            },
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-norm-std-1e30",
        with_card(
            "normalization std 1e30",
            |c| c["normalization"]["std_mm"][0] = 1e30.into(),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-norm-std-negative",
        with_card(
            "normalization std -1",
            |c| c["normalization"]["std_mm"][1] = (-1.0).into(),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "card-centre-scale-1e9",
        with_card(
            "centre_scale_mm 1e9 (found by the fuzzer)",
            |c| c["normalization"]["centre_scale_mm"] = 1e9.into(),
            Expect::Failure,
            seeds,
        ),
    );

    // weights
    {
        let w = &seeds.weights;
        let n = u64::from_le_bytes(w[..8].try_into()?) as usize;
        let mut header: Value = serde_json::from_slice(&w[8..8 + n])?;
        if let Some(o) = header.as_object_mut() {
            for (k, v) in o.iter_mut() {
                if k != "__metadata__" {
                    v["dtype"] = "I32".into();
                }
            }
        }
        let text = header.to_string();
        let mut bytes = (text.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(text.as_bytes());
        bytes.extend_from_slice(&w[8 + n..]);
        let mut s = spec(
            "weights",
            "every tensor relabelled I32".into(),
            predict_args("scan.exr", "{dir}", h, None),
            Expect::Failure,
        );
        s.seed_files.insert("scan.exr".into(), "scan.exr".into());
        s.model_files.push("model.json".into());
        add(
            "weights-i32",
            finish(
                s,
                vec!["out.json".into()],
                BTreeMap::from([("model.safetensors".to_string(), bytes)]),
            ),
        );
    }

    // standard output
    for (name, kind, json) in [
        ("outputs-info-closed-pipe", StdoutKind::ClosedPipe, false),
        ("outputs-info-dev-full", StdoutKind::Full, true),
    ] {
        let mut args = vec!["info".to_string(), "{dir}/scan.exr".into()];
        if json {
            args.push("--json".into());
        }
        let mut s = spec("outputs", name.into(), args, Expect::Failure);
        s.seed_files.insert("scan.exr".into(), "scan.exr".into());
        s.stdout = kind;
        add(name, finish(s, Vec::new(), BTreeMap::new()));
    }

    // PLY
    add(
        "ply-face-huge-no-properties",
        with_file(
            "ply",
            "element face 100000000 with no properties",
            "scan.ply",
            ply_with_header(seeds, |l| {
                let at = l.len() - 1;
                l.insert(at, "element face 100000000".into());
            }),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "ply-x-twice",
        with_file(
            "ply",
            "property x declared twice",
            "scan.ply",
            ply_with_header(seeds, |l| {
                if let Some(i) = l.iter().position(|x| x.ends_with(" x")) {
                    let dup = l[i].clone();
                    l.insert(i + 1, dup);
                }
            }),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "ply-grid-mismatch",
        with_file(
            "ply",
            "obj_info num_cols one more than the grid",
            "scan.ply",
            ply_with_header(seeds, |l| {
                for x in l.iter_mut() {
                    if let Some(v) = x.strip_prefix("obj_info num_cols ") {
                        *x = format!(
                            "obj_info num_cols {}",
                            v.trim().parse::<u64>().unwrap_or(0) + 1
                        );
                    }
                }
            }),
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "ply-x-typed-int",
        with_file(
            "ply",
            "x typed int (found by the fuzzer)",
            "scan.ply",
            ply_with_header(seeds, |l| {
                if let Some(x) = l
                    .iter_mut()
                    .find(|x| x.starts_with("property") && x.ends_with(" x"))
                {
                    *x = "property int x".into();
                }
            }),
            Expect::Failure,
            seeds,
        ),
    );
    {
        let mut b = seeds.ply_ascii.clone();
        for c in b.iter_mut() {
            if *c == b'\n' {
                *c = b'\r';
            }
        }
        add(
            "ply-cr-only",
            with_file(
                "ply",
                "CR-only line endings",
                "scan.ply",
                b,
                Expect::Failure,
                seeds,
            ),
        );
    }
    {
        let header =
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\ncomment ".to_vec();
        let mut c = with_file(
            "ply",
            "a header line with no newline in a 3 GB sparse file",
            "scan.ply",
            header,
            Expect::Failure,
            seeds,
        );
        c.spec.sparse.insert("scan.ply".into(), 3 << 30);
        add("ply-header-no-newline-sparse", c);
    }

    // EXR
    {
        let mut c = with_file(
            "exr",
            "the seed scan extended (sparse) to 2 GB",
            "scan.exr",
            seeds.exr.clone(),
            Expect::Failure,
            seeds,
        );
        c.spec.sparse.insert("scan.exr".into(), 2 << 30);
        add("exr-sparse-2gb", c);
    }
    let mut b = seeds.exr.clone();
    if crate::gen::chunks_at_one_offset(&mut b) {
        add(
            "exr-chunks-one-offset",
            with_file(
                "exr",
                "every chunk-table entry points at the first chunk",
                "scan.exr",
                b,
                Expect::Failure,
                seeds,
            ),
        );
    }
    let mut b = seeds.exr.clone();
    if crate::gen::chunks_all_row_0(&mut b) {
        add(
            "exr-chunks-all-row-0",
            with_file(
                "exr",
                "every chunk claims row 0",
                "scan.exr",
                b,
                Expect::Failure,
                seeds,
            ),
        );
    }
    for (name, byte) in [
        ("exr-channel-cr", b'\r'),
        ("exr-channel-bel", 0x07),
        ("exr-channel-esc", 0x1b),
        ("exr-channel-us", 0x1f),
    ] {
        add(
            name,
            with_file(
                "exr",
                &format!("a channel name with {byte:#x} (found by the fuzzer)"),
                "scan.exr",
                exr_channel_byte(seeds, byte),
                Expect::Failure,
                seeds,
            ),
        );
    }

    // nonsense point sets
    let c = &seeds.cloud;
    let mut one = vec![[0.0f32; 3]; c.len()];
    if let Some(i) = (0..c.len()).find(|&i| bin_cloud::is_valid_point(&c.points()[i])) {
        one[i] = c.points()[i];
    }
    add(
        "points-one-valid",
        with_file(
            "points",
            "one valid point",
            "scan.exr",
            exr_of(&StructuredCloud::new(c.width(), c.height(), one)?)?,
            Expect::Failure,
            seeds,
        ),
    );
    add(
        "points-1x1",
        with_file(
            "points",
            "a 1 x 1 scan",
            "scan.exr",
            exr_of(&StructuredCloud::new(1, 1, vec![[10.0, 20.0, 900.0]])?)?,
            Expect::Failure,
            seeds,
        ),
    );
    let behind: Vec<[f32; 3]> = c.points().iter().map(|p| [p[0], p[1], -p[2]]).collect();
    add(
        "points-behind-camera",
        with_file(
            "points",
            "every point behind the camera",
            "scan.exr",
            exr_of(&StructuredCloud::new(c.width(), c.height(), behind)?)?,
            Expect::Failure,
            seeds,
        ),
    );

    // cases files
    let mut cases_case = |name: &str, why: &str, edit: &dyn Fn(&mut Value)| {
        let mut v = seeds.cases.clone();
        edit(&mut v);
        let args = crate::gen::pose_from_lines_args("paper");
        out.push((
            name.to_string(),
            finish(
                spec("cases", why.into(), args, Expect::Any),
                vec!["out.json".into()],
                BTreeMap::from([("cases.json".to_string(), v.to_string().into_bytes())]),
            ),
        ));
    };
    cases_case("cases-height-1e300", "bin_height 1e300", &|v| {
        v["cases"][0]["bin_height"] = 1e300.into()
    });
    cases_case(
        "cases-line-1e6",
        "a line coordinate 1e6 mm (found by the fuzzer)",
        &|v| v["cases"][1]["lines"][2][5] = 1e6.into(),
    );
    cases_case(
        "cases-negative-std",
        "normalized with a negative std",
        &|v| {
            v["cases"][0]["normalized"] =
                serde_json::json!({"means": [0.0, 0.0, 1000.0], "stds": [-100.0, 100.0, 100.0]});
        },
    );
    cases_case("cases-std-1e30", "normalized with std 1e30", &|v| {
        v["cases"][0]["normalized"] =
            serde_json::json!({"means": [0.0, 0.0, 1000.0], "stds": [1e30, 1e30, 1e30]});
    });

    // hostile file systems
    let mut fs_case = |name: &str, why: &str, f: &dyn Fn(&mut Case)| {
        let mut c = on_seed_scan(
            "outputs",
            why,
            predict_args("scan.exr", "{model}", h, Some(top)),
            Expect::Any,
        );
        f(&mut c);
        out.push((name.to_string(), c));
    };
    fs_case(
        "outputs-planted-link",
        "out.json is a planted link to another file",
        &|c| {
            c.spec.keep.clear();
            c.files.remove("out.json");
            c.spec.links.insert("out.json".into(), "victim.txt".into());
            c.spec.victims.push("victim.txt".into());
            c.files
                .insert("victim.txt".into(), b"must not change\n".to_vec());
        },
    );
    fs_case("outputs-fifo", "out.json is a FIFO", &|c| {
        c.spec.keep.clear();
        c.files.remove("out.json");
        c.spec.fifos.push("out.json".into());
    });
    fs_case(
        "outputs-second-unwritable",
        "--ply in /proc after --json and --png",
        &|c| {
            c.spec.args.extend([
                "--png".into(),
                "{dir}/out.png".into(),
                "--ply".into(),
                "/proc/no/such/out.ply".into(),
            ]);
            c.spec.keep.push("out.png".into());
            c.files
                .insert("out.png".into(), crate::gen::PREVIOUS.to_vec());
            c.spec.expect = Expect::Failure;
        },
    );
    fs_case("scan-fifo", "the scan is a FIFO", &|c| {
        c.spec.seed_files.clear();
        c.spec.fifos.push("scan.exr".into());
        c.spec.expect = Expect::Failure;
    });
    Ok(out)
}
