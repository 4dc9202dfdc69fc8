//! Q8_0 products of our own, the way llama.cpp runs them: the activations quantized to Q8_0
//! once per product, integer dot products on the 32-weight blocks, the blocks' scales applied
//! in f32. At load the blocks of every eight weight rows are interleaved (the same bytes
//! rearranged, still the only copy: eight f16 scales, then four weights of each row at a
//! time), so that one register holds four weights of each of the eight rows against four
//! activations broadcast to them: the eight rows' sums sit in its lanes, the scales convert
//! eight at once, and a group's weights are one sequential read. Decoding's rows take these
//! tiles (candle's block dot paid a call, a run-time feature check and a `half` call per
//! block: 3x the bandwidth bound; our first tiles, on ggml's row-major 34-byte blocks, 2x); a
//! prefill's take the banded f32 GEMM ([`super::blocks`]).

use half::f16;
use rayon::prelude::*;

use super::cpu::{features, Vnni};
use super::interleaved::{by_rows, tile_by_row, Dots, Groups, Layout, GROUP_ROWS};

/// Weights per block.
pub const BLOCK: usize = 32;
/// Bytes per block: the f16 scale, then 32 int8 weights (ggml's `block_q8_0`).
pub const BLOCK_BYTES: usize = 34;
/// Bytes of one group's block: the eight rows' f16 scales, then `[chunk of 4][row][4]` int8
/// weights (8 x 34 in ggml's layout).
pub const GROUP_BLOCK_BYTES: usize = 2 * GROUP_ROWS + GROUP_ROWS * BLOCK;

/// Blocks of activations per quantizing task.
const QUANTIZE_TASK_BLOCKS: usize = 512;

/// Rows of activations in Q8_0: their int8 quants, and each block's scale as ggml stores it
/// (rounded to f16), kept in f32 for the products.
pub struct Activations {
    quants: Vec<i8>,
    scales: Vec<f32>,
    blocks: usize,
}

impl Activations {
    /// `xs`, rows of `k` values (`k` a multiple of 32), quantized as ggml's `quantize_row_q8_0`
    /// does: the scale is the block's largest magnitude over 127, each value rounded to the
    /// nearest step.
    pub fn quantize(xs: &[f32], k: usize) -> Self {
        debug_assert!(k.is_multiple_of(BLOCK) && xs.len().is_multiple_of(k));
        let mut quants = vec![0i8; xs.len()];
        let mut scales = vec![0f32; xs.len() / BLOCK];
        // Decoding's single row is quantized on the calling thread.
        quants
            .par_chunks_mut(BLOCK)
            .zip(scales.par_iter_mut())
            .zip(xs.par_chunks(BLOCK))
            .with_min_len(QUANTIZE_TASK_BLOCKS)
            .for_each(|((q, scale), x)| *scale = quantize_block(x, q));
        Self {
            quants,
            scales,
            blocks: k / BLOCK,
        }
    }

    fn rows(&self) -> usize {
        self.scales.len() / self.blocks
    }

    fn row(&self, i: usize) -> Row<'_> {
        Row {
            quants: &self.quants[i * self.blocks * BLOCK..(i + 1) * self.blocks * BLOCK],
            scales: &self.scales[i * self.blocks..(i + 1) * self.blocks],
        }
    }
}

fn quantize_block(x: &[f32], q: &mut [i8]) -> f32 {
    let amax = x.iter().fold(0f32, |m, v| m.max(v.abs()));
    let d = amax / 127.0;
    let id = if d != 0.0 { 1.0 / d } else { 0.0 };
    for (q, &v) in q.iter_mut().zip(x) {
        *q = (v * id).round() as i8;
    }
    f16::from_f32(d).to_f32()
}

/// One row of quantized activations.
#[derive(Clone, Copy)]
struct Row<'a> {
    quants: &'a [i8],
    scales: &'a [f32],
}

/// The instruction set the tiles run on, chosen once from the CPU's features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Portable,
    /// `vpmaddubsw` + `vpmaddwd`.
    Avx2,
    /// `vpdpbusd` in AVX512-VNNI's encoding, on 256-bit registers (AVX512-VL).
    Avx512Vnni,
    /// `vpdpbusd`, AVX-VNNI's encoding.
    AvxVnni,
}

impl Isa {
    /// The fastest this CPU runs.
    pub fn best() -> Self {
        let f = features();
        if !(f.avx2_fma && f.f16c) {
            return Self::Portable;
        }
        match f.vnni {
            Vnni::Avx512 => Self::Avx512Vnni,
            Vnni::Avx => Self::AvxVnni,
            Vnni::None => Self::Avx2,
        }
    }

    /// Every one this CPU runs (for the tests).
    pub fn available() -> Vec<Self> {
        let best = Self::best();
        let mut all = vec![Self::Portable];
        if best != Self::Portable {
            all.push(Self::Avx2);
        }
        if matches!(best, Self::Avx512Vnni | Self::AvxVnni) {
            all.push(best);
        }
        all
    }
}

/// `rows` rows of `cols / 32` Q8_0 blocks as ggml lays them out, every eight rows
/// interleaved.
pub fn interleave(blocks: &[u8], rows: usize, cols: usize) -> Groups {
    let layout = Layout {
        block_weights: BLOCK,
        block_bytes: BLOCK_BYTES,
        group_block_bytes: GROUP_BLOCK_BYTES,
    };
    Groups::interleave(blocks, rows, cols, &layout, interleave_row)
}

/// Row `r` of a group's block from its ggml block.
fn interleave_row(block: &[u8], r: usize, out: &mut [u8]) {
    out[2 * r..2 * r + 2].copy_from_slice(&block[..2]);
    for (c, four) in block[2..].chunks_exact(4).enumerate() {
        let at = 2 * GROUP_ROWS + (c * GROUP_ROWS + r) * 4;
        out[at..at + 4].copy_from_slice(four);
    }
}

/// Whole groups of eight rows of `k` weights dequantized into `out` (`[8 x groups, k]`):
/// candle's arithmetic (each weight times its block's scale in f32), so every value is the
/// same bit for bit, in loops compiled for AVX2 where the CPU has it (candle's, on the default
/// target's SSE2, took ~1 ns a weight).
pub fn dequantize_groups(groups: &[u8], k: usize, out: &mut [f32]) {
    let group_bytes = k / BLOCK * GROUP_BLOCK_BYTES;
    assert_eq!(
        groups.len() / group_bytes * GROUP_ROWS * k,
        out.len(),
        "[8 x groups, {k}]"
    );
    #[cfg(target_arch = "x86_64")]
    if Isa::best() != Isa::Portable {
        for (group, out) in groups
            .chunks_exact(group_bytes)
            .zip(out.chunks_exact_mut(GROUP_ROWS * k))
        {
            // SAFETY: the CPU has AVX2 and F16C (`Isa::best`); the group holds `k / 32`
            // blocks and `out` its eight rows of `k`.
            unsafe { x86::dequantize_group(group, k, out) };
        }
        return;
    }
    dequantize_body(groups, k, out)
}

fn dequantize_body(groups: &[u8], k: usize, out: &mut [f32]) {
    let group_bytes = k / BLOCK * GROUP_BLOCK_BYTES;
    for (group, out) in groups
        .chunks_exact(group_bytes)
        .zip(out.chunks_exact_mut(GROUP_ROWS * k))
    {
        for (b, block) in group.chunks_exact(GROUP_BLOCK_BYTES).enumerate() {
            let scales: [f32; GROUP_ROWS] = std::array::from_fn(|r| {
                f16::from_le_bytes([block[2 * r], block[2 * r + 1]]).to_f32()
            });
            for (c, chunk) in block[2 * GROUP_ROWS..]
                .chunks_exact(4 * GROUP_ROWS)
                .enumerate()
            {
                for (r, (four, d)) in chunk.chunks_exact(4).zip(scales).enumerate() {
                    let at = r * k + b * BLOCK + 4 * c;
                    for (y, &q) in out[at..at + 4].iter_mut().zip(four) {
                        *y = f32::from(q as i8) * d;
                    }
                }
            }
        }
    }
}

/// `out = x W^T`, `out` `[m, n]` for `m` rows of `x` and the `n` rows of `w`.
pub fn matmul(isa: Isa, w: &Groups, x: &Activations, out: &mut [f32]) {
    assert_eq!(
        x.blocks * BLOCK,
        w.dims().1,
        "activations as wide as the weights"
    );
    let tile = |group: &[u8], rows: &[Row]| group_tile(isa, group, rows);
    w.matmul(x.rows(), |i| x.row(i), tile, out);
}

/// A group's eight weight rows against up to four activation rows: `[row][weight row]`.
fn group_tile(isa: Isa, group: &[u8], x: &[Row]) -> Dots {
    // `Isa::best` chose the instruction set from the CPU's features; `group` holds as many
    // blocks as every row of `x` (checked in `matmul`).
    #[cfg(target_arch = "x86_64")]
    match isa {
        Isa::Portable => {}
        Isa::Avx2 => return by_rows!(x86::tile_avx2, group, x),
        Isa::Avx512Vnni => return by_rows!(x86::tile_vnni512, group, x),
        Isa::AvxVnni => return by_rows!(x86::tile_avxvnni, group, x),
    }
    tile_by_row(x, |x| dots_portable(group, x))
}

fn dots_portable(group: &[u8], x: Row) -> [f32; GROUP_ROWS] {
    let mut out = [0f32; GROUP_ROWS];
    for (b, block) in group.chunks_exact(GROUP_BLOCK_BYTES).enumerate() {
        let quants = &x.quants[b * BLOCK..(b + 1) * BLOCK];
        for (r, out) in out.iter_mut().enumerate() {
            let d = f16::from_le_bytes([block[2 * r], block[2 * r + 1]]).to_f32();
            let mut dot = 0i32;
            for (c, xs) in quants.chunks_exact(4).enumerate() {
                let at = 2 * GROUP_ROWS + (c * GROUP_ROWS + r) * 4;
                for (&w, &x) in block[at..at + 4].iter().zip(xs) {
                    dot += i32::from(w as i8) * i32::from(x);
                }
            }
            *out += dot as f32 * (d * x.scales[b]);
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{Row, BLOCK, GROUP_BLOCK_BYTES, GROUP_ROWS};

    /// One tile's body for one encoding of the block dot product (`$dot`: 32 unsigned by 32
    /// signed bytes, four by four, added into 8 i32 sums).
    macro_rules! tile_kernel {
        ($name:ident, $features:literal, $dot:ident) => {
            /// Eight weight rows by `A` activation rows.
            ///
            /// # Safety
            /// The CPU has these features; `group` holds `x[a].scales.len()` blocks.
            #[target_feature(enable = $features)]
            pub unsafe fn $name<const A: usize>(group: &[u8], x: &[Row]) -> [[f32; GROUP_ROWS]; A] {
                let blocks = x[0].scales.len();
                debug_assert!(group.len() >= blocks * GROUP_BLOCK_BYTES);
                let mut acc = [_mm256_setzero_ps(); A];
                for b in 0..blocks {
                    let block = group.as_ptr().add(b * GROUP_BLOCK_BYTES);
                    let d = _mm256_cvtph_ps(_mm_loadu_si128(block.cast()));
                    let quants = block.add(2 * GROUP_ROWS);
                    let mut sums = [_mm256_setzero_si256(); A];
                    for c in 0..BLOCK / 4 {
                        let w = _mm256_loadu_si256(quants.add(c * 4 * GROUP_ROWS).cast());
                        // |w| unsigned and x with w's sign: the signed product as the
                        // unsigned-by-signed instructions take it.
                        let magnitude = _mm256_sign_epi8(w, w);
                        for a in 0..A {
                            let four = x[a].quants.as_ptr().add(b * BLOCK + 4 * c).cast::<i32>();
                            let xq = _mm256_set1_epi32(four.read_unaligned());
                            sums[a] = $dot(sums[a], magnitude, _mm256_sign_epi8(xq, w));
                        }
                    }
                    for a in 0..A {
                        let dx = _mm256_set1_ps(*x[a].scales.get_unchecked(b));
                        let sums = _mm256_cvtepi32_ps(sums[a]);
                        acc[a] = _mm256_fmadd_ps(sums, _mm256_mul_ps(d, dx), acc[a]);
                    }
                }
                let mut out = [[0f32; GROUP_ROWS]; A];
                for a in 0..A {
                    _mm256_storeu_ps(out[a].as_mut_ptr(), acc[a]);
                }
                out
            }
        };
    }

    /// A group's eight rows dequantized into `out` (`[8, k]`): two chunks' worth of a row
    /// (eight weights) at a time, taken out of the interleaving by two unpacks.
    ///
    /// # Safety
    /// The CPU has AVX2 and F16C; `group` holds `k / 32` blocks, `out` `8 x k` values.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn dequantize_group(group: &[u8], k: usize, out: &mut [f32]) {
        debug_assert!(group.len() >= k / BLOCK * GROUP_BLOCK_BYTES && out.len() >= GROUP_ROWS * k);
        let out = out.as_mut_ptr();
        for b in 0..k / BLOCK {
            let block = group.as_ptr().add(b * GROUP_BLOCK_BYTES);
            let d = _mm256_cvtph_ps(_mm_loadu_si128(block.cast()));
            let scales: [__m256; GROUP_ROWS] =
                std::array::from_fn(|r| _mm256_permutevar8x32_ps(d, _mm256_set1_epi32(r as i32)));
            let quants = block.add(2 * GROUP_ROWS);
            for c in (0..BLOCK / 4).step_by(2) {
                let first = _mm256_loadu_si256(quants.add(c * 4 * GROUP_ROWS).cast());
                let second = _mm256_loadu_si256(quants.add((c + 1) * 4 * GROUP_ROWS).cast());
                // Per 128-bit lane, each row's four weights of both chunks side by side:
                // rows 0, 1 | 4, 5 and rows 2, 3 | 6, 7.
                let even = _mm256_unpacklo_epi32(first, second);
                let odd = _mm256_unpackhi_epi32(first, second);
                let halves = [
                    _mm256_castsi256_si128(even),
                    _mm256_castsi256_si128(odd),
                    _mm256_extracti128_si256(even, 1),
                    _mm256_extracti128_si256(odd, 1),
                ];
                for (h, half) in halves.into_iter().enumerate() {
                    for (i, eight) in [half, _mm_srli_si128(half, 8)].into_iter().enumerate() {
                        let r = 2 * h + i;
                        let values = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(eight));
                        let at = out.add(r * k + b * BLOCK + 4 * c);
                        _mm256_storeu_ps(at, _mm256_mul_ps(values, scales[r]));
                    }
                }
            }
        }
    }

    tile_kernel!(tile_avx2, "avx2,fma,f16c", dot_maddubs);
    tile_kernel!(
        tile_vnni512,
        "avx2,fma,f16c,avx512vnni,avx512vl",
        dot_vnni512
    );
    tile_kernel!(tile_avxvnni, "avx2,fma,f16c,avxvnni", dot_avxvnni);

    #[inline]
    #[target_feature(enable = "avx2")]
    fn dot_maddubs(acc: __m256i, u: __m256i, s: __m256i) -> __m256i {
        // No saturation: |w| <= 128 and |x| <= 127, so a pair's sum is below 2^15.
        let pairs = _mm256_maddubs_epi16(u, s);
        _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, _mm256_set1_epi16(1)))
    }

    #[inline]
    #[target_feature(enable = "avx512vnni,avx512vl")]
    fn dot_vnni512(acc: __m256i, u: __m256i, s: __m256i) -> __m256i {
        _mm256_dpbusd_epi32(acc, u, s)
    }

    #[inline]
    #[target_feature(enable = "avxvnni")]
    fn dot_avxvnni(acc: __m256i, u: __m256i, s: __m256i) -> __m256i {
        _mm256_dpbusd_avx_epi32(acc, u, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::blocks::PREFILL_ROWS;
    use crate::kernels::interleaved::test_data::{as_bytes, assert_each_near, random};
    use crate::kernels::interleaved::BAND_GROUPS;
    use candle_core::quantized::k_quants::{BlockQ8_0, GgmlType};

    /// candle's Q8_0 blocks of `w`.
    fn blocks(w: &[f32]) -> Vec<BlockQ8_0> {
        let mut blocks = vec![BlockQ8_0::zeros(); w.len() / BLOCK];
        BlockQ8_0::from_float(w, &mut blocks);
        blocks
    }

    #[test]
    fn activations_quantize_as_candles_q8_0_blocks() {
        let x = random(4 * 64, 3);
        let ours = Activations::quantize(&x, 64);
        for (b, block) in as_bytes(&blocks(&x)).chunks_exact(BLOCK_BYTES).enumerate() {
            let scale = f16::from_le_bytes([block[0], block[1]]).to_f32();
            assert_eq!(ours.scales[b], scale);
            let quants: Vec<i8> = block[2..].iter().map(|&q| q as i8).collect();
            assert_eq!(&ours.quants[b * BLOCK..(b + 1) * BLOCK], &quants[..]);
        }
    }

    #[test]
    fn every_instruction_set_equals_candles_block_dot() {
        // Weight rows that fill neither a band nor a group; activation rows that fill no
        // tile, up to the most a product takes here (a prefill's rows take the banded GEMM).
        let (n, k) = (GROUP_ROWS * BAND_GROUPS + 13, 256);
        let wblocks = blocks(&random(n * k, 1));
        let weights = interleave(as_bytes(&wblocks), n, k);
        for m in [1, 2, 7, PREFILL_ROWS - 1] {
            let x = random(m * k, 2 + m as u32);
            let xblocks = blocks(&x);
            let acts = Activations::quantize(&x, k);
            for isa in Isa::available() {
                let mut out = vec![f32::NAN; m * n];
                matmul(isa, &weights, &acts, &mut out);
                assert_each_near(&out, n, &format!("{isa:?}, m {m}"), |i, j| {
                    let xb = &xblocks[i * k / BLOCK..(i + 1) * k / BLOCK];
                    let wb = &wblocks[j * k / BLOCK..(j + 1) * k / BLOCK];
                    BlockQ8_0::vec_dot(k, wb, xb)
                });
            }
        }
    }

    #[test]
    fn interleaved_groups_dequantize_as_candles_rows_bit_for_bit() {
        let (n, k) = (2 * GROUP_ROWS, 96);
        let w = random(n * k, 9);
        let wblocks = blocks(&w);
        let weights = interleave(as_bytes(&wblocks), n, k);
        let mut candle = vec![0f32; n * k];
        BlockQ8_0::to_float(&wblocks, &mut candle);
        let mut ours = vec![f32::NAN; n * k];
        dequantize_groups(weights.bytes(), k, &mut ours);
        assert_eq!(ours, candle);
    }
}
