//! The inference thread count: candle's kernels and GEMM both run on rayon's global pool and
//! read `RAYON_NUM_THREADS` for their split, so one setting governs all of them.

use anyhow::{bail, Context, Result};

/// Sets the thread count for every kernel; call once, before the first inference.
pub fn set_num_threads(n: usize) -> Result<()> {
    if n == 0 {
        bail!("the thread count must be at least 1");
    }
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .context("the inference thread pool was already started")
}
