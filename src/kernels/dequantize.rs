//! Blocks to f32 for the prefill's banded GEMM, on the blocks' bytes as ggml lays them out:
//! candle's arithmetic, so every value is the same bit for bit, in loops the compiler
//! vectorizes, compiled for AVX2 where the CPU has it (candle's, on the default target's
//! SSE2, took ~1 ns a weight: 3 s of the 7B's prefill on two cores).

use candle_core::quantized::GgmlDType;
use half::f16;

#[cfg(target_arch = "x86_64")]
use super::cpu::has_avx2_fma;
use super::q8_0::{BLOCK as Q8_0_WEIGHTS, BLOCK_BYTES as Q8_0_BYTES};

/// Bytes of a q4k super-block of 256 weights: f16 d and dmin, 12 bytes of 6-bit scales and
/// mins, 128 of nibbles.
const Q4K_BYTES: usize = 144;

/// `blocks` of `dtype` decoded into `out`, which holds exactly their weights.
pub fn dequantize(dtype: GgmlDType, blocks: &[u8], out: &mut [f32]) -> candle_core::Result<()> {
    if !matches!(dtype, GgmlDType::Q8_0 | GgmlDType::Q4K) {
        candle_core::bail!("no dequantization for {dtype:?}");
    }
    let (bytes, weights) = (dtype.type_size(), dtype.block_size());
    if !blocks.len().is_multiple_of(bytes) || blocks.len() / bytes * weights != out.len() {
        candle_core::bail!(
            "{} bytes of {dtype:?} blocks do not hold {} weights",
            blocks.len(),
            out.len()
        );
    }
    let q8_0 = dtype == GgmlDType::Q8_0;
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe {
            if q8_0 {
                q8_0_avx2(blocks, out)
            } else {
                q4k_avx2(blocks, out)
            }
        }
        return Ok(());
    }
    if q8_0 {
        q8_0_body(blocks, out)
    } else {
        q4k_body(blocks, out)
    }
    Ok(())
}

/// The loops compiled for AVX2 + FMA: inlined there, they vectorize 8 lanes wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn q8_0_avx2(blocks: &[u8], out: &mut [f32]) {
    q8_0_body(blocks, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn q4k_avx2(blocks: &[u8], out: &mut [f32]) {
    q4k_body(blocks, out)
}

#[inline(always)]
fn scale(block: &[u8], at: usize) -> f32 {
    f16::from_le_bytes([block[at], block[at + 1]]).to_f32()
}

#[inline(always)]
fn q8_0_body(blocks: &[u8], out: &mut [f32]) {
    for (block, y) in blocks
        .chunks_exact(Q8_0_BYTES)
        .zip(out.chunks_exact_mut(Q8_0_WEIGHTS))
    {
        let d = scale(block, 0);
        for (y, &q) in y.iter_mut().zip(&block[2..]) {
            *y = f32::from(q as i8) * d;
        }
    }
}

/// ggml's `get_scale_min_k4`: the 6-bit scale and min of sub-block `j` of 8.
#[inline(always)]
fn scale_min(j: usize, q: &[u8]) -> (f32, f32) {
    let (d, m) = if j < 4 {
        (q[j] & 63, q[j + 4] & 63)
    } else {
        (
            (q[j + 4] & 0xF) | ((q[j - 4] >> 6) << 4),
            (q[j + 4] >> 4) | ((q[j] >> 6) << 4),
        )
    };
    (f32::from(d), f32::from(m))
}

#[inline(always)]
fn q4k_body(blocks: &[u8], out: &mut [f32]) {
    for (block, y) in blocks
        .chunks_exact(Q4K_BYTES)
        .zip(out.chunks_exact_mut(256))
    {
        let (d, min) = (scale(block, 0), scale(block, 2));
        let scales = &block[4..16];
        // Four groups of 64 weights: 32 bytes of nibbles, low ones first.
        for (g, (q, y)) in block[16..]
            .chunks_exact(32)
            .zip(y.chunks_exact_mut(64))
            .enumerate()
        {
            let (sc, m) = scale_min(2 * g, scales);
            let (d1, m1) = (d * sc, min * m);
            let (sc, m) = scale_min(2 * g + 1, scales);
            let (d2, m2) = (d * sc, min * m);
            let (low, high) = y.split_at_mut(32);
            for ((lo, hi), &q) in low.iter_mut().zip(high.iter_mut()).zip(q) {
                *lo = d1 * f32::from(q & 0xF) - m1;
                *hi = d2 * f32::from(q >> 4) - m2;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::quantized::k_quants::{BlockQ4K, BlockQ8_0, GgmlType};

    fn bytes<T>(blocks: &[T]) -> &[u8] {
        // SAFETY: ggml's blocks are plain `repr(C)` bytes.
        unsafe { std::slice::from_raw_parts(blocks.as_ptr().cast(), std::mem::size_of_val(blocks)) }
    }

    #[test]
    fn equals_candles_bit_for_bit() {
        let w: Vec<f32> = (0..4 * 1024)
            .map(|i| ((i * 7919) % 509) as f32 / 97.0 - 2.5)
            .collect();
        let mut ours = vec![0f32; w.len()];
        let mut candle = vec![0f32; w.len()];
        let mut q8 = vec![BlockQ8_0::zeros(); w.len() / 32];
        BlockQ8_0::from_float(&w, &mut q8);
        dequantize(GgmlDType::Q8_0, bytes(&q8), &mut ours).unwrap();
        BlockQ8_0::to_float(&q8, &mut candle);
        assert_eq!(ours, candle);
        let mut q4 = vec![BlockQ4K::zeros(); w.len() / 256];
        BlockQ4K::from_float(&w, &mut q4);
        dequantize(GgmlDType::Q4K, bytes(&q4), &mut ours).unwrap();
        BlockQ4K::to_float(&q4, &mut candle);
        assert_eq!(ours, candle);
        assert!(dequantize(GgmlDType::Q4K, bytes(&q4), &mut ours[1..]).is_err());
    }
}
