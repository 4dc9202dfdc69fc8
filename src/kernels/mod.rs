//! CPU kernels candle lacks, as custom ops (forward only: inference never needs a gradient),
//! and where they serve: f32 work on the CPU ([`native_kernels`]); anything else (a GPU, or
//! the portable set chosen for the process) takes candle's ops, which every device has.
//!
//! - [`Gemv`]: up to [`STREAMED_ROWS`] rows times a `[k, n]` weight. candle's GEMM packs the
//!   weight for every product and reads it at a fraction of the memory bandwidth; a decode
//!   token (one robot's row, or a batch of robots' rows) is exactly such products, so this one
//!   streams the weight once for all its rows, split over the thread pool.
//! - [`RowDot`]: the same for a weight kept as published, `[n, k]` (the LM head).
//! - [`silu_mul`]: Llama's `silu(gate) * up` over a fused `[rows, 2m]` gate/up output, in one
//!   pass and on every thread (candle's unary and binary maps run on one thread).
//! - [`transpose`]: a blocked, parallel 2-D transpose for laying out weights at load (candle's
//!   strided copy walks one element at a time, seconds for a large checkpoint).
//! - [`bias_epilogue`]: a product's bias, and the ViT MLP's GELU after it, in one parallel
//!   pass (candle's broadcast add and its erf run on one thread, the erf at ~10 ns a value;
//!   ours vectorizes, see [`vexp`]).
//! - [`scaled_softmax`]: attention's `softmax(scores * scale + mask)` in one parallel pass
//!   (candle's scale and mask broadcast are two single-threaded passes over every score).
//! - [`attention`]: scaled dot-product attention in one parallel pass.
//! - [`blocks`]: products with weights in ggml blocks (q8_0, q4k; [`q8_0`], [`q4k`]).

pub mod attention;
pub mod blocks;
pub mod cpu;
mod elementwise;
mod interleaved;
mod products;
pub mod q4k;
pub mod q8_0;
pub mod vexp;

use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{CpuStorage, Device, Layout, Result, Tensor};

pub use elementwise::{bias_epilogue, scaled_softmax, silu_mul, transpose, Epilogue};
pub use products::{Gemv, RowDot, STREAMED_ROWS};

/// Set once for the process: candle's ops everywhere, as on a GPU.
static PORTABLE_KERNELS: AtomicBool = AtomicBool::new(false);

/// Runs every product, softmax and epilogue through candle's ops, as a GPU runs them, so that
/// the device path is exercised (and checked against the goldens) on the CPU. For the whole
/// process: set it before the first model runs.
pub fn use_portable_kernels() {
    PORTABLE_KERNELS.store(true, Ordering::Relaxed);
}

/// Whether our CPU kernels serve this tensor (its device is the CPU and the portable set was
/// not chosen); anything else takes candle's ops, which every device has.
pub fn native_kernels(t: &Tensor) -> bool {
    native_device(t.device())
}

/// Whether our CPU kernels serve tensors on `device`.
pub fn native_device(device: &Device) -> bool {
    device.is_cpu() && !PORTABLE_KERNELS.load(Ordering::Relaxed)
}

pub(crate) fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<f32>()?[start..end]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

/// An output that parallel tasks write into, each its own disjoint part.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);

// SAFETY: the tasks that share it write disjoint parts (each user says which).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }

    /// # Safety
    /// `at..at + len` lies within the output, and no other task touches it.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, at: usize, len: usize) -> &mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add(at), len)
    }
}
