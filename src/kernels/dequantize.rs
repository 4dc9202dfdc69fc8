//! Q8_0 blocks to f32 for the prefill's banded GEMM, on the blocks' bytes as ggml lays them
//! out: candle's arithmetic, so every value is the same bit for bit, in a loop the compiler
//! vectorizes, compiled for AVX2 where the CPU has it (candle's, on the default target's
//! SSE2, took ~1 ns a weight).

use half::f16;

#[cfg(target_arch = "x86_64")]
use super::cpu::has_avx2_fma;
use super::q8_0::{BLOCK, BLOCK_BYTES};

/// Q8_0 `blocks` decoded into `out`, which holds exactly their weights.
pub fn dequantize_q8_0(blocks: &[u8], out: &mut [f32]) -> candle_core::Result<()> {
    if !blocks.len().is_multiple_of(BLOCK_BYTES) || blocks.len() / BLOCK_BYTES * BLOCK != out.len()
    {
        candle_core::bail!(
            "{} bytes of Q8_0 blocks do not hold {} weights",
            blocks.len(),
            out.len()
        );
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe { q8_0_avx2(blocks, out) };
        return Ok(());
    }
    q8_0_body(blocks, out);
    Ok(())
}

/// The loop compiled for AVX2 + FMA: inlined there, it vectorizes 8 lanes wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn q8_0_avx2(blocks: &[u8], out: &mut [f32]) {
    q8_0_body(blocks, out)
}

#[inline(always)]
fn q8_0_body(blocks: &[u8], out: &mut [f32]) {
    for (block, y) in blocks
        .chunks_exact(BLOCK_BYTES)
        .zip(out.chunks_exact_mut(BLOCK))
    {
        let d = f16::from_le_bytes([block[0], block[1]]).to_f32();
        for (y, &q) in y.iter_mut().zip(&block[2..]) {
            *y = f32::from(q as i8) * d;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::quantized::k_quants::{BlockQ8_0, GgmlType};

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
        dequantize_q8_0(bytes(&q8), &mut ours).unwrap();
        BlockQ8_0::to_float(&q8, &mut candle);
        assert_eq!(ours, candle);
        assert!(dequantize_q8_0(bytes(&q8), &mut ours[1..]).is_err());
    }
}
