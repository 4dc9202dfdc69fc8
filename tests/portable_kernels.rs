//! The device path on the CPU: with the portable kernels, every product, softmax, epilogue,
//! mask and greedy pick goes through candle's ops, the code a GPU runs. Its own test binary:
//! the choice holds for the whole process.

use std::path::Path;

use candle_core::DType;
use gated_vla::bench::goldens;
use gated_vla::runtime::ComputeDevice;

#[test]
fn portable_kernels_reproduce_the_goldens_and_vla_cache_stays_exact() {
    gated_vla::kernels::use_portable_kernels();
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    for dtype in [DType::F32, DType::BF16] {
        let report = goldens::check(&fixtures, ComputeDevice::Cpu, dtype).unwrap();
        assert!(report.pass, "{}", goldens::markdown(&report));
        assert!(report.variants.iter().all(|v| v.cache_exact));
    }
}
