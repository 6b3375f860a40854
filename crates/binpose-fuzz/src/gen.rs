//! Case generators: structured mutations of the committed seeds, one generator per input kind.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use bin_cloud::StructuredCloud;
use rand::seq::IndexedRandom;
use rand::Rng;
use serde_json::Value;

use crate::case::{Case, CaseSpec, Expect, StdoutKind};

/// The input kinds cases are made for.
pub const TARGETS: [&str; 8] = [
    "exr", "ply", "points", "args", "cases", "card", "weights", "outputs",
];

/// The seeds, in memory.
pub struct Seeds {
    /// A small scan as EXR (ZIP, B,G,R float).
    pub exr: Vec<u8>,
    /// The same scan as an organised ASCII PLY.
    pub ply_ascii: Vec<u8>,
    /// The same scan as an organised binary PLY.
    pub ply_binary: Vec<u8>,
    /// The scan itself.
    pub cloud: StructuredCloud,
    /// A `pose-from-lines` cases file.
    pub cases: Value,
    /// The shipped model's card.
    pub card: Value,
    /// The shipped model's weights.
    pub weights: Vec<u8>,
    /// The scan's bin height and top, mm.
    pub bin_height: f64,
    /// Outer length and width, mm.
    pub bin_top: [f64; 2],
}

impl Seeds {
    /// Reads the seed folder (see `make_seeds`) and the model bundle `model`.
    pub fn load(dir: &Path, model: &Path) -> Result<Self> {
        let read = |name: &str| {
            std::fs::read(dir.join(name))
                .with_context(|| format!("seed {}", dir.join(name).display()))
        };
        let meta: Value = serde_json::from_slice(&read("seeds.json")?)?;
        let num = |k: &str| meta[k].as_f64().with_context(|| format!("seeds.json: {k}"));
        let exr = read("scan.exr")?;
        let cloud = bin_cloud::read_exr(&dir.join("scan.exr"))?.cloud;
        Ok(Self {
            exr,
            ply_ascii: read("scan_ascii.ply")?,
            ply_binary: read("scan_binary.ply")?,
            cloud,
            cases: serde_json::from_slice(&read("cases.json")?)?,
            card: serde_json::from_slice(
                &std::fs::read(model.join("model.json")).context("the model's model.json")?,
            )?,
            weights: std::fs::read(model.join("model.safetensors"))
                .context("the model's model.safetensors")?,
            bin_height: num("bin_height_mm")?,
            bin_top: [num("bin_length_mm")?, num("bin_width_mm")?],
        })
    }
}

pub(crate) const PREVIOUS: &[u8] = b"an earlier result that a failed run must not touch\n";

pub(crate) fn spec(target: &str, why: String, args: Vec<String>, expect: Expect) -> CaseSpec {
    CaseSpec {
        target: target.into(),
        why,
        args,
        expect,
        keep: Vec::new(),
        victims: Vec::new(),
        links: BTreeMap::new(),
        fifos: Vec::new(),
        dirs: Vec::new(),
        sparse: BTreeMap::new(),
        stdout: StdoutKind::File,
        seed_files: BTreeMap::new(),
        model_files: Vec::new(),
    }
}

pub(crate) fn fmt(x: f64) -> String {
    format!("{x:?}")
}

/// `predict {dir}/scan --model MODEL --bin-height H --bin-top L W --json {dir}/out.json`, with
/// an earlier `out.json` that must survive a failure.
fn predict(
    seeds: &Seeds,
    scan: &str,
    model: &str,
    rng: &mut impl Rng,
) -> (Vec<String>, Vec<String>) {
    let mut a: Vec<String> = vec![
        "predict".into(),
        format!("{{dir}}/{scan}"),
        "--model".into(),
        model.into(),
        format!("--bin-height={}", fmt(seeds.bin_height)),
    ];
    if rng.random_bool(0.5) {
        a.extend([
            "--bin-top".into(),
            fmt(seeds.bin_top[0]),
            fmt(seeds.bin_top[1]),
        ]);
    }
    let solver = ["refined", "robust", "paper"]
        .choose(rng)
        .copied()
        .unwrap_or("refined");
    a.extend(["--solver".into(), solver.into()]);
    a.extend(["--json".into(), "{dir}/out.json".into()]);
    (a, vec!["out.json".into()])
}

pub(crate) fn finish(
    mut spec: CaseSpec,
    keep: Vec<String>,
    mut files: BTreeMap<String, Vec<u8>>,
) -> Case {
    for k in &keep {
        files.entry(k.clone()).or_insert_with(|| PREVIOUS.to_vec());
    }
    spec.keep = keep;
    Case { spec, files }
}

/// One case for `target`.
pub fn make_case(target: &str, seeds: &Seeds, rng: &mut impl Rng) -> Result<Case> {
    match target {
        "exr" => Ok(exr_case(seeds, rng)),
        "ply" => Ok(ply_case(seeds, rng)),
        "points" => points_case(seeds, rng),
        "args" => Ok(args_case(rng)),
        "cases" => Ok(cases_case(seeds, rng)),
        "card" => Ok(card_case(seeds, rng)),
        "weights" => Ok(weights_case(seeds, rng)),
        "outputs" => Ok(outputs_case(seeds, rng)),
        other => anyhow::bail!("unknown fuzz target {other:?} (one of {TARGETS:?})"),
    }
}

// ---------------------------------------------------------------- bytes

const INTERESTING_U32: [u32; 10] = [
    0,
    1,
    2,
    0x7fff_ffff,
    0xffff_ffff,
    0x8000_0000,
    0x1_0000,
    0x4000_0000,
    0xffff,
    0x100,
];

/// A generic byte mutation; returns what it did.
fn mutate_bytes(b: &mut Vec<u8>, rng: &mut impl Rng, hot: std::ops::Range<usize>) -> String {
    if b.is_empty() {
        b.push(0);
    }
    let pick = |rng: &mut dyn rand::RngCore, len: usize| -> usize {
        let hot_end = hot.end.min(len);
        if hot.start < hot_end && rng.random_bool(0.7) {
            rng.random_range(hot.start..hot_end)
        } else {
            rng.random_range(0..len)
        }
    };
    match rng.random_range(0..6) {
        0 => {
            let n = rng.random_range(1..16);
            for _ in 0..n {
                let i = pick(rng, b.len());
                b[i] ^= 1 << rng.random_range(0..8);
            }
            format!("{n} bit flips")
        }
        1 => {
            let i = pick(rng, b.len().saturating_sub(4).max(1));
            let v = *INTERESTING_U32.choose(rng).unwrap_or(&0);
            let end = (i + 4).min(b.len());
            b[i..end].copy_from_slice(&v.to_le_bytes()[..end - i]);
            format!("u32 {v:#x} at {i}")
        }
        2 => {
            let n = rng.random_range(0..b.len());
            b.truncate(n);
            format!("truncated to {n} bytes")
        }
        3 => {
            let i = pick(rng, b.len());
            let n = rng.random_range(1..64).min(b.len() - i);
            b.drain(i..i + n);
            format!("{n} bytes removed at {i}")
        }
        4 => {
            let i = pick(rng, b.len());
            let n = rng.random_range(1..64);
            let junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            b.splice(i..i, junk);
            format!("{n} random bytes inserted at {i}")
        }
        _ => {
            let i = pick(rng, b.len());
            let n = rng.random_range(1..256).min(b.len() - i);
            let block = b[i..i + n].to_vec();
            b.splice(i..i, block);
            format!("{n} bytes repeated at {i}")
        }
    }
}

// ---------------------------------------------------------------- EXR

/// Where the (single-part) chunk table starts and how many entries it has: the header's
/// attributes (name, type, size, value) are walked to its end; the first entry points right
/// behind the table.
pub(crate) fn exr_table(b: &[u8]) -> Option<(usize, usize)> {
    let mut p = 8;
    loop {
        let name_end = p + b.get(p..)?.iter().position(|&c| c == 0)?;
        if name_end == p {
            p += 1;
            break;
        }
        let type_end = name_end + 1 + b.get(name_end + 1..)?.iter().position(|&c| c == 0)?;
        let size = i32::from_le_bytes(b.get(type_end + 1..type_end + 5)?.try_into().ok()?);
        p = type_end + 5 + usize::try_from(size).ok()?;
    }
    let first = u64::from_le_bytes(b.get(p..p + 8)?.try_into().ok()?) as usize;
    let count = first.checked_sub(p)? / 8;
    (count > 0 && first < b.len()).then_some((p, count))
}

/// Points every chunk-table entry at the first chunk; false when no table is found.
pub(crate) fn chunks_at_one_offset(b: &mut [u8]) -> bool {
    let Some((table, count)) = exr_table(b) else {
        return false;
    };
    let first: [u8; 8] = match b[table..table + 8].try_into() {
        Ok(f) => f,
        Err(_) => return false,
    };
    for i in 1..count {
        b[table + 8 * i..table + 8 * i + 8].copy_from_slice(&first);
    }
    true
}

/// Makes every chunk claim row 0 (the table intact); false when no table is found.
pub(crate) fn chunks_all_row_0(b: &mut [u8]) -> bool {
    let Some((table, count)) = exr_table(b) else {
        return false;
    };
    for i in 0..count {
        let entry = b[table + 8 * i..table + 8 * i + 8]
            .try_into()
            .unwrap_or([0; 8]);
        let at = u64::from_le_bytes(entry) as usize;
        if at + 4 <= b.len() {
            b[at..at + 4].copy_from_slice(&0i32.to_le_bytes());
        }
    }
    true
}

/// Sets the first byte of the first channel's name; false when there is no channel list.
pub(crate) fn channel_name_byte(b: &mut [u8], byte: u8) -> bool {
    let Some(at) = find(b, b"channels", 0) else {
        return false;
    };
    // name \0 type ("chlist") \0 size (4 bytes), then the first channel's name
    let name_at = at + "channels".len() + 1 + "chlist".len() + 1 + 4;
    match b.get_mut(name_at) {
        Some(c) => {
            *c = byte;
            true
        }
        None => false,
    }
}

pub(crate) fn find(hay: &[u8], needle: &[u8], from: usize) -> Option<usize> {
    (from..hay.len().saturating_sub(needle.len())).find(|&i| &hay[i..i + needle.len()] == needle)
}

fn exr_case(seeds: &Seeds, rng: &mut impl Rng) -> Case {
    let mut b = seeds.exr.clone();
    let header_end = exr_table(&b).map(|(p, _)| p).unwrap_or(400);
    let mut expect = Expect::Any;
    let mut sparse = BTreeMap::new();
    let why = match rng.random_range(0..10) {
        0..=3 => mutate_bytes(&mut b, rng, 0..header_end + 64),
        4 | 5 => {
            // an attribute's value: name \0 type \0 size(4) value
            let names: [&[u8]; 6] = [
                b"dataWindow",
                b"displayWindow",
                b"channels",
                b"compression",
                b"lineOrder",
                b"pixelAspectRatio",
            ];
            let name = names.choose(rng).copied().unwrap_or(b"dataWindow");
            match find(&b, name, 0) {
                Some(at) => {
                    let ty_end =
                        find(&b, b"\0", at + name.len() + 1).unwrap_or(at + name.len() + 1);
                    let value = ty_end + 1 + 4;
                    let off = value + 4 * rng.random_range(0..4);
                    let v = *INTERESTING_U32.choose(rng).unwrap_or(&0);
                    if off + 4 <= b.len() {
                        b[off..off + 4].copy_from_slice(&v.to_le_bytes());
                    }
                    format!(
                        "{} value word {} set to {v:#x}",
                        String::from_utf8_lossy(name),
                        (off - value) / 4
                    )
                }
                None => mutate_bytes(&mut b, rng, 0..header_end),
            }
        }
        6 if chunks_at_one_offset(&mut b) => {
            expect = Expect::Failure;
            "every chunk-table entry points at the first chunk".into()
        }
        7 if chunks_all_row_0(&mut b) => {
            expect = Expect::Failure;
            "every chunk claims row 0".into()
        }
        8 if channel_name_byte(
            &mut b,
            [0x1b, b'\r', b'\n', 0x07]
                .choose(rng)
                .copied()
                .unwrap_or(0x1b),
        ) =>
        {
            "a channel name with a control character".into()
        }
        6..=8 => mutate_bytes(&mut b, rng, 0..header_end),
        _ => {
            let len = *[1u64 << 31, 3 << 30, 1 << 33]
                .choose(rng)
                .unwrap_or(&(1 << 31));
            sparse.insert("scan.exr".to_string(), len);
            format!("the file extended (sparse) to {len} bytes")
        }
    };
    let (args, keep) = predict(seeds, "scan.exr", "{model}", rng);
    let mut s = spec("exr", why, args, expect);
    s.sparse = sparse;
    finish(s, keep, BTreeMap::from([("scan.exr".to_string(), b)]))
}

// ---------------------------------------------------------------- PLY

fn ply_case(seeds: &Seeds, rng: &mut impl Rng) -> Case {
    let ascii = rng.random_bool(0.5);
    let mut b = if ascii {
        seeds.ply_ascii.clone()
    } else {
        seeds.ply_binary.clone()
    };
    let end = find(&b, b"end_header\n", 0)
        .map(|i| i + "end_header\n".len())
        .unwrap_or(200);
    let header = String::from_utf8_lossy(&b[..end]).to_string();
    let body = b[end..].to_vec();
    let mut lines: Vec<String> = header.lines().map(str::to_string).collect();
    let mut expect = Expect::Any;
    let huge = [
        "0",
        "1",
        "2",
        "299",
        "2147483647",
        "4294967297",
        "18446744073709551615",
        "-1",
        "1e9",
        "16777216",
    ];
    let why = match rng.random_range(0..10) {
        0 => {
            let n = huge.choose(rng).copied().unwrap_or("0");
            for l in &mut lines {
                if l.starts_with("element vertex") {
                    *l = format!("element vertex {n}");
                }
            }
            format!("element vertex {n}")
        }
        1 => {
            let n = huge.choose(rng).copied().unwrap_or("0");
            let at = lines.len().saturating_sub(1);
            lines.insert(at, format!("element face {n}"));
            format!("an element face {n} with no properties")
        }
        2 => {
            if let Some(i) = lines
                .iter()
                .position(|l| l.starts_with("property") && l.ends_with(" x"))
            {
                let l = lines[i].clone();
                lines.insert(i + 1, l);
            }
            expect = Expect::Failure;
            "property x declared twice".into()
        }
        3 => {
            let ty = [
                "uchar",
                "double",
                "int",
                "list uchar int",
                "float128",
                "short",
            ]
            .choose(rng)
            .copied()
            .unwrap_or("uchar");
            if let Some(l) = lines.iter_mut().find(|l| l.starts_with("property")) {
                let name = l.rsplit(' ').next().unwrap_or("x").to_string();
                *l = format!("property {ty} {name}");
            }
            format!("first property typed {ty}")
        }
        4 => {
            let n = ["0", "1", "2", "65537", "4294967296", "3", "100000"]
                .choose(rng)
                .copied()
                .unwrap_or("0");
            let which = if rng.random_bool(0.5) {
                "num_cols"
            } else {
                "num_rows"
            };
            for l in &mut lines {
                if l.starts_with(&format!("obj_info {which}")) {
                    *l = format!("obj_info {which} {n}");
                }
            }
            format!("obj_info {which} {n}")
        }
        5 => {
            let text = lines.join("\r") + "\r";
            let mut out = text.into_bytes();
            out.extend_from_slice(&body);
            b = out;
            return ply_finish(
                seeds,
                b,
                "CR line endings in the header".into(),
                Expect::Any,
                rng,
            );
        }
        6 => {
            let mut out = lines[..lines.len().saturating_sub(1)]
                .join("\n")
                .into_bytes();
            out.push(b'\n');
            out.extend(std::iter::repeat_n(b'a', rng.random_range(1..200_000)));
            return ply_finish(
                seeds,
                out,
                "a header that never ends".into(),
                Expect::Failure,
                rng,
            );
        }
        7 if ascii => {
            let mut text = String::from_utf8_lossy(&body).to_string();
            let tok = [
                "nan",
                "inf",
                "-inf",
                "1e39",
                "x",
                "-0",
                "1e-46",
                "99999999999999999999",
            ]
            .choose(rng)
            .copied()
            .unwrap_or("nan");
            let n = rng.random_range(1..50);
            for _ in 0..n {
                let at = rng.random_range(0..text.len().max(1));
                if let Some(sp) = text[at..].find(' ') {
                    let start = at + sp + 1;
                    let stop = text[start..]
                        .find([' ', '\n'])
                        .map(|e| start + e)
                        .unwrap_or(text.len());
                    text.replace_range(start..stop, tok);
                }
            }
            let mut out = lines.join("\n").into_bytes();
            out.push(b'\n');
            out.extend_from_slice(text.as_bytes());
            return ply_finish(
                seeds,
                out,
                format!("{n} values set to {tok}"),
                Expect::Any,
                rng,
            );
        }
        _ => {
            let why = mutate_bytes(&mut b, rng, 0..end + 32);
            return ply_finish(seeds, b, why, Expect::Any, rng);
        }
    };
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    out.extend_from_slice(&body);
    ply_finish(seeds, out, why, expect, rng)
}

fn ply_finish(
    seeds: &Seeds,
    bytes: Vec<u8>,
    why: String,
    expect: Expect,
    rng: &mut impl Rng,
) -> Case {
    let (args, keep) = predict(seeds, "scan.ply", "{model}", rng);
    finish(
        spec("ply", why, args, expect),
        keep,
        BTreeMap::from([("scan.ply".to_string(), bytes)]),
    )
}

// ---------------------------------------------------------------- nonsense points

fn points_case(seeds: &Seeds, rng: &mut impl Rng) -> Result<Case> {
    let c = &seeds.cloud;
    let (cloud, why) = match rng.random_range(0..5) {
        0 => {
            let k = [0usize, 1, 2, 10, 150, 299]
                .choose(rng)
                .copied()
                .unwrap_or(0);
            let mut pts = vec![[0.0f32; 3]; c.len()];
            let valid: Vec<usize> = (0..c.len())
                .filter(|&i| bin_cloud::is_valid_point(&c.points()[i]))
                .collect();
            for &i in valid.iter().take(k) {
                pts[i] = c.points()[i];
            }
            (
                StructuredCloud::new(c.width(), c.height(), pts)?,
                format!("{k} valid points"),
            )
        }
        1 => {
            let pts = c.points().iter().map(|p| [p[0], p[1], -p[2]]).collect();
            (
                StructuredCloud::new(c.width(), c.height(), pts)?,
                "every point behind the camera".into(),
            )
        }
        2 => (
            StructuredCloud::new(1, 1, vec![[10.0, 20.0, 900.0]])?,
            "a 1 x 1 scan".into(),
        ),
        3 => {
            let pts = vec![[f32::NAN; 3]; c.len()];
            (
                StructuredCloud::new(c.width(), c.height(), pts)?,
                "every point NaN".into(),
            )
        }
        _ => {
            let p = [
                rng.random_range(-500.0..500.0),
                rng.random_range(-500.0..500.0),
                rng.random_range(300.0..3000.0),
            ];
            let pts = vec![p; c.len()];
            (
                StructuredCloud::new(c.width(), c.height(), pts)?,
                "every point the same".into(),
            )
        }
    };
    let tmp = tempfile::tempdir()?;
    let as_ply = rng.random_bool(0.4);
    let name = if as_ply { "scan.ply" } else { "scan.exr" };
    let path = tmp.path().join(name);
    if as_ply {
        bin_cloud::ply::write_ply(
            &path,
            &cloud,
            None,
            &[],
            &bin_cloud::ply::PlyWriteOptions {
                organised: true,
                ..Default::default()
            },
        )?;
    } else {
        bin_cloud::write_exr(&path, &cloud, &Default::default())?;
    }
    let (args, keep) = predict(seeds, name, "{model}", rng);
    let expect = if why == "every point the same" {
        Expect::Any
    } else {
        Expect::Failure
    };
    Ok(finish(
        spec("points", why, args, expect),
        keep,
        BTreeMap::from([(name.to_string(), std::fs::read(&path)?)]),
    ))
}

// ---------------------------------------------------------------- sizes on the command line

fn args_case(rng: &mut impl Rng) -> Case {
    let hostile = [
        1e20,
        1e10,
        1e9,
        1e300,
        1e-300,
        -1.0,
        0.0,
        5001.0,
        9.99,
        f64::NAN,
        f64::INFINITY,
        217.5,
        600.0,
    ];
    let h = *hostile.choose(rng).unwrap_or(&1e20);
    let top = rng.random_bool(0.6).then(|| {
        [
            *hostile.choose(rng).unwrap_or(&1e20),
            *hostile.choose(rng).unwrap_or(&1e20),
        ]
    });
    let plausible = |x: f64| (10.0..=5000.0).contains(&x);
    let ok = plausible(h) && top.is_none_or(|[l, w]| plausible(l) && plausible(w));
    let mut a: Vec<String> = vec![
        "predict".into(),
        "{dir}/scan.exr".into(),
        "--model".into(),
        "{model}".into(),
        format!("--bin-height={}", fmt(h)),
    ];
    if let Some([l, w]) = top {
        a.push("--bin-top".into());
        a.push(fmt(l));
        a.push(fmt(w));
    }
    a.extend(["--json".into(), "{dir}/out.json".into()]);
    let why = format!("--bin-height {h:e} --bin-top {top:?}");
    let expect = if ok { Expect::Any } else { Expect::Failure };
    let mut s = spec("args", why, a, expect);
    s.seed_files.insert("scan.exr".into(), "scan.exr".into());
    finish(s, vec!["out.json".into()], BTreeMap::new())
}

// ---------------------------------------------------------------- JSON

const INTERESTING_NUMBERS: [&str; 16] = [
    "0",
    "-1",
    "1",
    "2",
    "3",
    "64",
    "1000000",
    "1000000000",
    "1e20",
    "1e300",
    "-1e300",
    "1e-300",
    "18446744073709551615",
    "9.2e18",
    "-0.0",
    "1e400",
];

/// Mutates one node of a JSON value (biased towards the `focus` keys); returns the new text.
fn mutate_json(v: &Value, focus: &[&str], rng: &mut impl Rng) -> (String, String) {
    match rng.random_range(0..10) {
        0 => {
            let text = v.to_string();
            let n = rng.random_range(0..text.len().max(1));
            (
                text[..n].to_string(),
                format!("truncated to {n} characters"),
            )
        }
        1 => {
            let depth = *[100usize, 10_000, 200_000].choose(rng).unwrap_or(&10_000);
            (
                "[".repeat(depth) + &"]".repeat(depth),
                format!("arrays nested {depth} deep"),
            )
        }
        _ => {
            let mut v = v.clone();
            let mut paths = Vec::new();
            collect_paths(&v, String::new(), &mut paths);
            let focused: Vec<&String> = paths
                .iter()
                .filter(|p| focus.iter().any(|f| p.contains(f)))
                .collect();
            let path = if !focused.is_empty() && rng.random_bool(0.8) {
                focused.choose(rng).map(|p| p.to_string())
            } else {
                paths.choose(rng).cloned()
            }
            .unwrap_or_default();
            let replacement = match rng.random_range(0..6) {
                0..=2 => INTERESTING_NUMBERS
                    .choose(rng)
                    .copied()
                    .unwrap_or("0")
                    .to_string(),
                3 => ["null", "\"x\"", "[]", "{}", "true", "\"\\u001b[31m\""]
                    .choose(rng)
                    .copied()
                    .unwrap_or("null")
                    .to_string(),
                4 => "[1e300, -1e300, 0]".to_string(),
                _ => "DELETE".to_string(),
            };
            let placeholder = "\"__FUZZ__\"";
            let why = format!("{path} = {replacement}");
            if replacement == "DELETE" {
                remove_at(&mut v, &path);
                (v.to_string(), why)
            } else {
                set_at(&mut v, &path, Value::String("__FUZZ__".into()));
                (v.to_string().replacen(placeholder, &replacement, 1), why)
            }
        }
    }
}

fn collect_paths(v: &Value, at: String, out: &mut Vec<String>) {
    match v {
        Value::Object(o) => {
            for (k, x) in o {
                let p = format!("{at}/{k}");
                out.push(p.clone());
                collect_paths(x, p, out);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate().take(40) {
                let p = format!("{at}/{i}");
                out.push(p.clone());
                collect_paths(x, p, out);
            }
        }
        _ => {}
    }
}

fn set_at(v: &mut Value, path: &str, new: Value) {
    if let Some(slot) = v.pointer_mut(path) {
        *slot = new;
    }
}

fn remove_at(v: &mut Value, path: &str) {
    let Some((parent, key)) = path.rsplit_once('/') else {
        return;
    };
    match v.pointer_mut(parent) {
        Some(Value::Object(o)) => {
            o.remove(key);
        }
        Some(Value::Array(a)) => {
            if let Ok(i) = key.parse::<usize>() {
                if i < a.len() {
                    a.remove(i);
                }
            }
        }
        _ => {}
    }
}

fn cases_case(seeds: &Seeds, rng: &mut impl Rng) -> Case {
    let (text, why) = mutate_json(
        &seeds.cases,
        &["bin_height", "bin_length", "normalized", "stds", "lines"],
        rng,
    );
    let solver = if rng.random_bool(0.5) {
        "paper"
    } else {
        "robust"
    };
    let args = pose_from_lines_args(solver);
    finish(
        spec("cases", why, args, Expect::Any),
        vec!["out.json".into()],
        BTreeMap::from([("cases.json".to_string(), text.into_bytes())]),
    )
}

/// `pose-from-lines --input {dir}/cases.json --output {dir}/out.json --solver SOLVER`.
pub(crate) fn pose_from_lines_args(solver: &str) -> Vec<String> {
    [
        "pose-from-lines",
        "--input",
        "{dir}/cases.json",
        "--output",
        "{dir}/out.json",
        "--solver",
        solver,
    ]
    .map(String::from)
    .to_vec()
}

fn card_case(seeds: &Seeds, rng: &mut impl Rng) -> Case {
    let (text, why) = mutate_json(
        &seeds.card,
        &["config", "normalization", "stage", "format"],
        rng,
    );
    let (args, keep) = predict(seeds, "scan.exr", "{dir}", rng);
    let mut s = spec("card", why, args, Expect::Any);
    s.seed_files.insert("scan.exr".into(), "scan.exr".into());
    s.model_files.push("model.safetensors".into());
    finish(
        s,
        keep,
        BTreeMap::from([("model.json".to_string(), text.into_bytes())]),
    )
}

fn weights_case(seeds: &Seeds, rng: &mut impl Rng) -> Case {
    let w = &seeds.weights;
    let n = w
        .get(..8)
        .and_then(|h| h.try_into().ok())
        .map(u64::from_le_bytes)
        .unwrap_or(0) as usize;
    let header: Option<Value> = w.get(8..8 + n).and_then(|h| serde_json::from_slice(h).ok());
    let mut expect = Expect::Any;
    let (bytes, why) = match (rng.random_range(0..5), header) {
        (0..=2, Some(mut h)) => {
            let names: Vec<String> = h
                .as_object()
                .map(|o| o.keys().filter(|k| *k != "__metadata__").cloned().collect())
                .unwrap_or_default();
            let name = names.choose(rng).cloned().unwrap_or_default();
            let why = match rng.random_range(0..3) {
                0 => {
                    let dt = ["I32", "I64", "U8", "BOOL", "F64", "F16", "U32"]
                        .choose(rng)
                        .copied()
                        .unwrap_or("I32");
                    h[&name]["dtype"] = Value::String(dt.into());
                    if dt == "I32" || dt == "U32" {
                        // same bytes, integer meaning: it would load and run
                        expect = Expect::Failure;
                    }
                    format!("{name} relabelled {dt}")
                }
                1 => {
                    let s = [
                        vec![0u64],
                        vec![1u64 << 40, 1 << 40],
                        vec![],
                        vec![3, 3, 3, 3, 3],
                    ]
                    .choose(rng)
                    .cloned()
                    .unwrap_or_default();
                    h[&name]["shape"] = serde_json::json!(s);
                    format!("{name} shape {s:?}")
                }
                _ => {
                    let off = [0u64, u64::MAX, 1 << 40, 7]
                        .choose(rng)
                        .copied()
                        .unwrap_or(0);
                    h[&name]["data_offsets"][1] = serde_json::json!(off);
                    format!("{name} data_offsets end {off}")
                }
            };
            let text = h.to_string();
            let mut out = (text.len() as u64).to_le_bytes().to_vec();
            out.extend_from_slice(text.as_bytes());
            out.extend_from_slice(&w[8 + n..]);
            (out, why)
        }
        (3, _) => {
            let mut out = w.clone();
            let v = [u64::MAX, 1 << 40, 0, (n + 1) as u64]
                .choose(rng)
                .copied()
                .unwrap_or(0);
            out[..8].copy_from_slice(&v.to_le_bytes());
            (out, format!("header length {v}"))
        }
        _ => {
            let mut out = w.clone();
            let why = mutate_bytes(&mut out, rng, 0..8 + n);
            (out, why)
        }
    };
    let (args, keep) = predict(seeds, "scan.exr", "{dir}", rng);
    let mut s = spec("weights", why, args, expect);
    s.seed_files.insert("scan.exr".into(), "scan.exr".into());
    s.model_files.push("model.json".into());
    finish(
        s,
        keep,
        BTreeMap::from([("model.safetensors".to_string(), bytes)]),
    )
}

// ---------------------------------------------------------------- hostile file systems

fn outputs_case(seeds: &Seeds, rng: &mut impl Rng) -> Case {
    let (mut args, keep) = predict(seeds, "scan.exr", "{model}", rng);
    let which = rng.random_range(0..9);
    let mut s = spec("outputs", String::new(), Vec::new(), Expect::Any);
    s.seed_files.insert("scan.exr".into(), "scan.exr".into());
    let mut files = BTreeMap::new();
    let mut keep = keep;
    match which {
        0 => {
            s.why = "out.json is a planted link to another file".into();
            keep.clear();
            s.links.insert("out.json".into(), "victim.txt".into());
            s.victims.push("victim.txt".into());
            files.insert("victim.txt".into(), b"must not change\n".to_vec());
        }
        1 => {
            s.why = "out.json is a FIFO".into();
            keep.clear();
            s.fifos.push("out.json".into());
        }
        2 => {
            s.why = "out.json is a folder".into();
            keep.clear();
            s.dirs.push("out.json".into());
        }
        3 => {
            s.why = "a second output that cannot be written".into();
            args.extend([
                "--png".into(),
                "{dir}/out.png".into(),
                "--ply".into(),
                "/proc/no/such/out.ply".into(),
            ]);
            keep.push("out.png".into());
            s.expect = Expect::Failure;
        }
        4 => {
            s.why = "the scan is a FIFO".into();
            s.seed_files.clear();
            s.fifos.push("scan.exr".into());
            s.expect = Expect::Failure;
        }
        5 => {
            s.why = "the scan is a dangling link".into();
            s.seed_files.clear();
            s.links.insert("scan.exr".into(), "nowhere.exr".into());
            s.expect = Expect::Failure;
        }
        6 => {
            s.why = "the scan is a folder".into();
            s.seed_files.clear();
            s.dirs.push("scan.exr".into());
            s.expect = Expect::Failure;
        }
        7 => {
            s.why = "standard output is a closed pipe".into();
            args = vec!["info".into(), "{dir}/scan.exr".into()];
            keep.clear();
            s.stdout = StdoutKind::ClosedPipe;
            s.expect = Expect::Failure;
        }
        _ => {
            s.why = "standard output is /dev/full".into();
            args = vec!["info".into(), "{dir}/scan.exr".into(), "--json".into()];
            keep.clear();
            s.stdout = StdoutKind::Full;
            s.expect = Expect::Failure;
        }
    }
    s.args = args;
    finish(s, keep, files)
}
