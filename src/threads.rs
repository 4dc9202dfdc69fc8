//! The inference thread pool. candle's GEMM, our kernels and the quantized products run on
//! rayon's global pool and read `RAYON_NUM_THREADS` for their split. candle's elementwise
//! kernels would take a barrier pool of their own, whose workers spin 25,000 rounds after
//! every op on the very cores the next GEMM wants (the vision towers at the `mid` preset took
//! 110 ms instead of 91 on 2 cores); that pool is kept empty, so those ops run on the thread
//! that calls them and one setting governs every parallel kernel. `RAYON_NUM_THREADS` is
//! always set: without it candle counts the physical cores by parsing /proc/cpuinfo at every
//! product (8% of a step at the tiny fixture's shapes).

use std::sync::OnceLock;

use anyhow::{bail, Context, Result};

static THREADS: OnceLock<usize> = OnceLock::new();

/// Puts every kernel on rayon's pool, of `threads` threads (candle's default, one per
/// physical core, when `None`). Call before the first inference; again with the same count
/// it does nothing (a node configured a second time), with another it fails: the pool cannot
/// be rebuilt.
pub fn configure(threads: Option<usize>) -> Result<()> {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    let n = threads.unwrap_or_else(candle_core::utils::get_num_threads);
    if n == 0 {
        bail!("the thread count must be at least 1");
    }
    if let Some(&running) = THREADS.get() {
        if running != n {
            bail!("the inference pool runs {running} threads already; {n} needs a restart");
        }
        return Ok(());
    }
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    let built = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global();
    // A pool something started before us is fine if it has the count.
    if built.is_err() && rayon::current_num_threads() != n {
        built.context("the inference thread pool was already started")?;
    }
    THREADS.set(n).ok();
    Ok(())
}
