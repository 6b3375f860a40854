//! Device selection: `--device cpu|cuda|cuda:N` as the command-line tools take it.
//!
//! The CPU is always there. CUDA needs a build with the `cuda` cargo feature (candle's CUDA
//! backend; `docs/gpu.md`) and, at run time, NVIDIA's driver and a GPU. Every way this can
//! fail once the program runs is a one-line error that says what to do, never a panic (a CUDA
//! build on a machine without the driver's library is stopped by the loader before that).

use candle_core::Device;

use crate::error::{LinedetError, Result};

/// Whether this build has candle's CUDA backend (the `cuda` feature).
pub fn cuda_built() -> bool {
    cfg!(feature = "cuda")
}

/// What `--device` names, before anything is opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    /// The CPU.
    Cpu,
    /// CUDA device `N` (`cuda` is `cuda:0`).
    Cuda(usize),
}

impl DeviceSpec {
    /// Parses `cpu`, `cuda` or `cuda:N` (case-insensitive, surrounding spaces ignored).
    pub fn parse(spec: &str) -> Result<Self> {
        let s = spec.trim().to_ascii_lowercase();
        let bad = |message: String| LinedetError::Device {
            spec: spec.to_string(),
            message,
        };
        match s.as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:") {
                Some(n) => n.parse::<usize>().map(Self::Cuda).map_err(|_| {
                    bad(format!(
                        "{n:?} is not a device number; use cuda:0, cuda:1, ..."
                    ))
                }),
                None => Err(bad("unknown device; use cpu, cuda or cuda:N".into())),
            },
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// Opens the device `spec` names (see [`DeviceSpec::parse`]).
///
/// Errors: an unknown name; CUDA in a build without the `cuda` feature (with the command that
/// builds it); CUDA with no driver, no GPU or no GPU of that number.
pub fn parse_device(spec: &str) -> Result<Device> {
    DeviceSpec::parse(spec)?.open()
}

impl DeviceSpec {
    /// Opens the device. Errors: CUDA in a build without the `cuda` feature (with the command
    /// that builds it); CUDA with no driver, no GPU or no GPU of that number.
    pub fn open(self) -> Result<Device> {
        open(self)
    }

    /// [`DeviceSpec::parse`] for clap's `value_parser` (the error as text).
    pub fn parse_arg(spec: &str) -> std::result::Result<Self, String> {
        Self::parse(spec).map_err(|e| e.to_string())
    }
}

fn open(parsed: DeviceSpec) -> Result<Device> {
    let spec = parsed.to_string();
    let ordinal = match parsed {
        DeviceSpec::Cpu => return Ok(Device::Cpu),
        DeviceSpec::Cuda(n) => n,
    };
    let fail = |message: String| LinedetError::Device {
        spec: spec.to_string(),
        message,
    };
    if !cuda_built() {
        return Err(fail(
            "this build has no CUDA support; rebuild with `cargo build --release --features cuda` \
             (see docs/gpu.md), or use --device cpu"
                .into(),
        ));
    }
    // candle links cudarc's driver API at build time: a CUDA build without NVIDIA's driver
    // library does not start (the loader says so), so here the driver is there and answers.
    Device::new_cuda(ordinal).map_err(|e| {
        fail(format!(
            "cannot open CUDA device {ordinal}: {} (is there a GPU with that number? \
             `nvidia-smi -L` lists them)",
            without_backtrace(&e)
        ))
    })
}

/// `e`'s message on one line: candle appends a backtrace when `RUST_BACKTRACE` is set.
fn without_backtrace(e: &candle_core::Error) -> String {
    let inner = match e {
        candle_core::Error::WithBacktrace { inner, .. } => inner.as_ref(),
        other => other,
    };
    inner
        .to_string()
        .lines()
        .next()
        .unwrap_or_default()
        .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_print_back() {
        assert_eq!(DeviceSpec::parse("cpu").unwrap(), DeviceSpec::Cpu);
        assert_eq!(DeviceSpec::parse(" CUDA ").unwrap(), DeviceSpec::Cuda(0));
        assert_eq!(DeviceSpec::parse("cuda:3").unwrap(), DeviceSpec::Cuda(3));
        assert_eq!(DeviceSpec::Cuda(3).to_string(), "cuda:3");
        for bad in ["", "tpu", "cuda:", "cuda:-1", "cuda:x", "cuda0"] {
            let e = DeviceSpec::parse(bad).unwrap_err().to_string();
            assert!(e.contains("cuda"), "{bad}: {e}");
        }
        assert!(parse_device("cpu").unwrap().is_cpu());
    }

    #[test]
    fn cuda_fails_in_one_line_without_the_feature_or_a_gpu() {
        // Either this build has no CUDA (then the error says how to build it) or it has and
        // this machine has no GPU (CI, the development machine): never a panic, one line.
        if let Err(e) = parse_device("cuda:0") {
            let e = e.to_string();
            assert!(!e.contains('\n'), "{e}");
            if cuda_built() {
                assert!(e.contains("cannot open CUDA device 0"), "{e}");
            } else {
                assert!(e.contains("--features cuda"), "{e}");
            }
        }
    }
}
