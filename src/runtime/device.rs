//! Where the engine runs: the CPU, or a CUDA device in a binary built with the `cuda` feature.

use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Device};

/// `cpu`, `cuda` (device 0) or `cuda:N`, as `--device` and the node's `device` parameter
/// take it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ComputeDevice {
    #[default]
    Cpu,
    Cuda(usize),
}

/// What keeps a device from being opened.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// A CPU-only binary asked for a GPU: the user rebuilds, nothing else helps.
    #[error(
        "{0} needs a binary built with the `cuda` cargo feature (launch_scripts/build_cuda.sh); \
         this one runs on the CPU only"
    )]
    NotBuilt(ComputeDevice),
    #[error("cannot open {device}")]
    Open {
        device: ComputeDevice,
        source: candle_core::Error,
    },
}

impl ComputeDevice {
    pub fn is_cpu(self) -> bool {
        self == Self::Cpu
    }

    /// The compute dtype when none is given: f32 on the CPU (the reference's numerics, and
    /// the fastest there); bf16 on a GPU (as OpenVLA is published and served), f32 when the
    /// LLM is quantized (the block products take f32 activations).
    pub fn default_dtype(self, quantized: bool) -> DType {
        match self {
            Self::Cuda(_) if !quantized => DType::BF16,
            _ => DType::F32,
        }
    }

    pub fn open(self) -> Result<Device, DeviceError> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(ordinal) => open_cuda(self, ordinal),
        }
    }
}

#[cfg(feature = "cuda")]
fn open_cuda(device: ComputeDevice, ordinal: usize) -> Result<Device, DeviceError> {
    Device::new_cuda(ordinal).map_err(|source| DeviceError::Open { device, source })
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(device: ComputeDevice, _: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NotBuilt(device))
}

/// A compute dtype as the CLI and the node name it: `f32`, `f16`, `bf16`, or `auto` (`None`:
/// the device's default).
pub fn parse_dtype(s: &str) -> anyhow::Result<Option<DType>> {
    match s {
        "auto" => Ok(None),
        "f32" => Ok(Some(DType::F32)),
        "f16" => Ok(Some(DType::F16)),
        "bf16" => Ok(Some(DType::BF16)),
        other => anyhow::bail!("unknown dtype {other:?} (expected auto, f32, f16 or bf16)"),
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl FromStr for ComputeDevice {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(Self::Cuda(n)),
                _ => anyhow::bail!("unknown device {other:?} (expected cpu, cuda or cuda:N)"),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_print_as_written() {
        for (text, device) in [
            ("cpu", ComputeDevice::Cpu),
            ("cuda", ComputeDevice::Cuda(0)),
            ("cuda:3", ComputeDevice::Cuda(3)),
        ] {
            assert_eq!(text.parse::<ComputeDevice>().unwrap(), device);
        }
        assert_eq!(ComputeDevice::Cuda(1).to_string(), "cuda:1");
        for bad in ["gpu", "cuda:", "cuda:x", "CPU"] {
            assert!(bad.parse::<ComputeDevice>().is_err(), "{bad}");
        }
    }

    #[test]
    fn dtypes_parse_with_auto_as_the_device_default() {
        assert_eq!(parse_dtype("auto").unwrap(), None);
        assert_eq!(parse_dtype("bf16").unwrap(), Some(DType::BF16));
        assert!(parse_dtype("f64").is_err());
    }

    #[test]
    fn gpu_defaults_to_bf16_unless_quantized() {
        assert_eq!(ComputeDevice::Cpu.default_dtype(false), DType::F32);
        assert_eq!(ComputeDevice::Cuda(0).default_dtype(false), DType::BF16);
        assert_eq!(ComputeDevice::Cuda(0).default_dtype(true), DType::F32);
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn a_cpu_build_names_the_feature_and_the_script() {
        let err = ComputeDevice::Cuda(0).open().unwrap_err();
        assert!(matches!(err, DeviceError::NotBuilt(_)));
        let text = err.to_string();
        assert!(text.contains("`cuda` cargo feature") && text.contains("build_cuda.sh"));
    }
}
