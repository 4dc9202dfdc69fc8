//! Q4_K products of our own, the way llama.cpp's repacked `q4_K_8x8` path runs them: at load
//! the blocks of every eight weight rows are interleaved (the same bytes, rearranged, still the
//! only copy of the weights), the activations are quantized to 8 bits once per product (ggml's
//! Q8_K: a scale per 256 values, and each 32 values' sum for the blocks' minimums), and one
//! `vpmaddubsw` multiplies four nibbles of each of the eight rows by four activations
//! broadcast to them. The eight rows' sums sit in the eight lanes of one register, so a tile of
//! eight weight rows by four activation rows lives in four registers, no horizontal sums: the
//! prefill's products run on integers at twice the f32 GEMM's multiply-adds an instruction, and
//! decoding's rows read each weight once.

use half::f16;
use rayon::prelude::*;

use super::cpu::features;
use super::interleaved::{by_rows, tile_by_row, Dots, Groups, Layout, GROUP_ROWS};

/// Weights per super-block.
pub const SUPER_BLOCK: usize = 256;
/// Bytes per super-block as ggml stores it (`block_q4_K`): f16 d and dmin, 12 bytes of 6-bit
/// scales and minimums, 128 bytes of nibbles.
pub const BLOCK_BYTES: usize = 144;
/// Weights per sub-block: each has its own scale and minimum.
const SUB_BLOCK: usize = 32;
/// Super-blocks of activations per quantizing task.
const QUANTIZE_TASK_BLOCKS: usize = 64;

// One group's super-block: the eight rows' blocks over the same 256 columns.
/// Eight f16 scales `d`, one a row.
const D_AT: usize = 0;
/// Eight f16 minimum scales `dmin`.
const DMIN_AT: usize = 16;
/// `[sub-block][row]` 6-bit scales, one byte each.
const SCALES_AT: usize = 32;
/// `[pair of sub-blocks][row][2]` 6-bit minimums: a row's two in neighbouring 16-bit lanes.
const MINS_AT: usize = 96;
/// `[pair of sub-blocks][chunk of 4][row][4]` bytes of nibbles: the low nibble of the pair's
/// first sub-block, the high of its second, as ggml pairs them.
const QUANTS_AT: usize = 160;
/// Bytes of one group's super-block (8 x 144 = 1152 in ggml's layout: the scales and
/// minimums take a byte each here instead of 6 bits).
const GROUP_BLOCK_BYTES: usize = QUANTS_AT + GROUP_ROWS * SUPER_BLOCK / 2;

/// `rows` rows of `cols / 256` Q4_K blocks as ggml lays them out, every eight rows
/// interleaved.
pub fn interleave(blocks: &[u8], rows: usize, cols: usize) -> Groups {
    let layout = Layout {
        block_weights: SUPER_BLOCK,
        block_bytes: BLOCK_BYTES,
        group_block_bytes: GROUP_BLOCK_BYTES,
    };
    Groups::interleave(blocks, rows, cols, &layout, interleave_row)
}

/// Row `r` of a group's super-block from its ggml block.
fn interleave_row(block: &[u8], r: usize, out: &mut [u8]) {
    out[D_AT + 2 * r..D_AT + 2 * r + 2].copy_from_slice(&block[0..2]);
    out[DMIN_AT + 2 * r..DMIN_AT + 2 * r + 2].copy_from_slice(&block[2..4]);
    for j in 0..SUPER_BLOCK / SUB_BLOCK {
        let (scale, min) = scale_min(j, &block[4..16]);
        out[SCALES_AT + GROUP_ROWS * j + r] = scale;
        out[MINS_AT + 2 * GROUP_ROWS * (j / 2) + 2 * r + j % 2] = min;
    }
    // ggml's 32 bytes of pair p hold sub-block 2p's weights in the low nibbles, 2p + 1's in
    // the high: four bytes (four weights of each) at a time go to this row's lane.
    for (p, pair) in block[16..].chunks_exact(SUB_BLOCK).enumerate() {
        for (c, chunk) in pair.chunks_exact(4).enumerate() {
            let at = QUANTS_AT + (p * 8 + c) * 4 * GROUP_ROWS + 4 * r;
            out[at..at + 4].copy_from_slice(chunk);
        }
    }
}

/// ggml's `get_scale_min_k4`: the 6-bit scale and minimum of sub-block `j` of 8.
fn scale_min(j: usize, q: &[u8]) -> (u8, u8) {
    if j < 4 {
        (q[j] & 63, q[j + 4] & 63)
    } else {
        (
            (q[j + 4] & 0xF) | ((q[j - 4] >> 6) << 4),
            (q[j + 4] >> 4) | ((q[j] >> 6) << 4),
        )
    }
}

/// Rows of activations in Q8_K: int8 quants, a scale per 256 values, and each 32 values'
/// sum of quants (what a sub-block's minimum multiplies).
pub struct Activations {
    quants: Vec<i8>,
    scales: Vec<f32>,
    sums: Vec<i16>,
    cols: usize,
}

impl Activations {
    /// `xs`, rows of `k` values (`k` a multiple of 256), quantized as candle's and ggml's
    /// `quantize_row_q8_K`: the value of largest magnitude maps to -127, each value rounded to
    /// the nearest step.
    pub fn quantize(xs: &[f32], k: usize) -> Self {
        assert!(k.is_multiple_of(SUPER_BLOCK) && xs.len().is_multiple_of(k));
        let mut quants = vec![0i8; xs.len()];
        let mut scales = vec![0f32; xs.len() / SUPER_BLOCK];
        let mut sums = vec![0i16; xs.len() / SUB_BLOCK];
        quants
            .par_chunks_mut(SUPER_BLOCK)
            .zip(scales.par_iter_mut())
            .zip(sums.par_chunks_mut(SUPER_BLOCK / SUB_BLOCK))
            .zip(xs.par_chunks(SUPER_BLOCK))
            .with_min_len(QUANTIZE_TASK_BLOCKS)
            .for_each(|(((q, scale), sums), x)| *scale = quantize_super_block(x, q, sums));
        Self {
            quants,
            scales,
            sums,
            cols: k,
        }
    }

    fn rows(&self) -> usize {
        self.quants.len() / self.cols
    }

    fn row(&self, i: usize) -> Row<'_> {
        let super_blocks = self.cols / SUPER_BLOCK;
        let sub_blocks = self.cols / SUB_BLOCK;
        Row {
            quants: &self.quants[i * self.cols..(i + 1) * self.cols],
            scales: &self.scales[i * super_blocks..(i + 1) * super_blocks],
            sums: &self.sums[i * sub_blocks..(i + 1) * sub_blocks],
        }
    }
}

fn quantize_super_block(x: &[f32], q: &mut [i8], sums: &mut [i16]) -> f32 {
    let (mut max, mut amax) = (0f32, 0f32);
    for &v in x {
        if amax < v.abs() {
            amax = v.abs();
            max = v;
        }
    }
    if amax == 0.0 {
        q.fill(0);
        sums.fill(0);
        return 0.0;
    }
    let iscale = -127.0 / max;
    for (q, &v) in q.iter_mut().zip(x) {
        *q = (iscale * v).round().clamp(-128.0, 127.0) as i8;
    }
    for (sum, q) in sums.iter_mut().zip(q.chunks_exact(SUB_BLOCK)) {
        *sum = q.iter().map(|&v| i16::from(v)).sum();
    }
    1.0 / iscale
}

/// One row of quantized activations.
#[derive(Clone, Copy)]
struct Row<'a> {
    quants: &'a [i8],
    scales: &'a [f32],
    sums: &'a [i16],
}

/// The instruction set the tiles run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Portable,
    /// `vpmaddubsw` + `vpmaddwd` on 256-bit registers, the scales converted by F16C.
    Avx2,
}

impl Isa {
    /// The fastest this CPU runs.
    pub fn best() -> Self {
        let f = features();
        if f.avx2_fma && f.f16c {
            Self::Avx2
        } else {
            Self::Portable
        }
    }

    /// Every one this CPU runs (for the tests).
    pub fn available() -> Vec<Self> {
        match Self::best() {
            Self::Avx2 => vec![Self::Portable, Self::Avx2],
            Self::Portable => vec![Self::Portable],
        }
    }
}

/// `out = x W^T`, `out` `[m, n]` for `m` rows of `x` and the `n` rows of `w`.
pub fn matmul(isa: Isa, w: &Groups, x: &Activations, out: &mut [f32]) {
    assert_eq!(x.cols, w.dims().1, "activations as wide as the weights");
    let tile = |group: &[u8], rows: &[Row]| group_tile(isa, group, rows);
    w.matmul(x.rows(), |i| x.row(i), tile, out);
}

/// A group's eight weight rows against up to four activation rows: `[row][weight row]`.
fn group_tile(isa: Isa, group: &[u8], x: &[Row]) -> Dots {
    // `Isa::best` chose AVX2 from the CPU's features; `group` holds as many super-blocks as
    // every row of `x` (their widths are checked in `matmul`).
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2 {
        return by_rows!(x86::tile, group, x);
    }
    tile_by_row(x, |x| dots_portable(group, x))
}

/// A group's eight dots with one activation row, in the order of the integer kernels: a
/// sub-block's products summed as integers, scaled by its 6-bit scale; the minimums against
/// the sub-blocks' sums; then the super-block's f16 scales in f32.
fn dots_portable(group: &[u8], x: Row) -> [f32; GROUP_ROWS] {
    let mut out = [0f32; GROUP_ROWS];
    for (s, block) in group.chunks_exact(GROUP_BLOCK_BYTES).enumerate() {
        let quants = &x.quants[s * SUPER_BLOCK..(s + 1) * SUPER_BLOCK];
        let sums = &x.sums[s * 8..(s + 1) * 8];
        for (r, out) in out.iter_mut().enumerate() {
            let (mut dot, mut mins) = (0i32, 0i32);
            for j in 0..SUPER_BLOCK / SUB_BLOCK {
                let (p, shift) = (j / 2, 4 * (j % 2));
                let mut sub = 0i32;
                for c in 0..8 {
                    let at = QUANTS_AT + (p * 8 + c) * 4 * GROUP_ROWS + 4 * r;
                    for t in 0..4 {
                        let w = i32::from((block[at + t] >> shift) & 0xF);
                        sub += w * i32::from(quants[j * SUB_BLOCK + 4 * c + t]);
                    }
                }
                dot += sub * i32::from(block[SCALES_AT + GROUP_ROWS * j + r]);
                let min = block[MINS_AT + 2 * GROUP_ROWS * p + 2 * r + j % 2];
                mins += i32::from(min) * i32::from(sums[j]);
            }
            let d = f16::from_le_bytes([block[D_AT + 2 * r], block[D_AT + 2 * r + 1]]).to_f32();
            let dmin =
                f16::from_le_bytes([block[DMIN_AT + 2 * r], block[DMIN_AT + 2 * r + 1]]).to_f32();
            *out += dot as f32 * (d * x.scales[s]) - mins as f32 * (dmin * x.scales[s]);
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{
        Row, DMIN_AT, D_AT, GROUP_BLOCK_BYTES, GROUP_ROWS, MINS_AT, QUANTS_AT, SCALES_AT,
        SUB_BLOCK, SUPER_BLOCK,
    };

    /// Eight weight rows by `A` activation rows.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C; `group` holds `x[a].scales.len()` super-blocks.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn tile<const A: usize>(group: &[u8], x: &[Row]) -> [[f32; GROUP_ROWS]; A] {
        let nibbles = _mm256_set1_epi8(0x0F);
        let super_blocks = x[0].scales.len();
        debug_assert!(group.len() >= super_blocks * GROUP_BLOCK_BYTES);
        let mut acc = [_mm256_setzero_ps(); A];
        for s in 0..super_blocks {
            let block = group.as_ptr().add(s * GROUP_BLOCK_BYTES);
            let quants: [*const i8; A] =
                std::array::from_fn(|a| x[a].quants.as_ptr().add(s * SUPER_BLOCK));
            let mut dots = [_mm256_setzero_si256(); A];
            for j in 0..SUPER_BLOCK / SUB_BLOCK {
                let chunks = block.add(QUANTS_AT + (j / 2) * SUB_BLOCK * GROUP_ROWS);
                let high = j % 2 == 1;
                // A sub-block's sums stay in 16 bits: 8 x 2 x 15 x 127 < 2^15.
                let mut sub = [_mm256_setzero_si256(); A];
                for c in 0..8 {
                    let w = _mm256_loadu_si256(chunks.add(c * 4 * GROUP_ROWS).cast());
                    let w = if high {
                        _mm256_and_si256(_mm256_srli_epi16(w, 4), nibbles)
                    } else {
                        _mm256_and_si256(w, nibbles)
                    };
                    for a in 0..A {
                        let four = quants[a].add(j * SUB_BLOCK + 4 * c).cast::<i32>();
                        let xq = _mm256_set1_epi32(four.read_unaligned());
                        sub[a] = _mm256_add_epi16(sub[a], _mm256_maddubs_epi16(w, xq));
                    }
                }
                // Each row's scale in both of its 16-bit lanes.
                let scales = _mm256_cvtepu8_epi32(_mm_loadl_epi64(
                    block.add(SCALES_AT + GROUP_ROWS * j).cast(),
                ));
                let scales = _mm256_or_si256(scales, _mm256_slli_epi32(scales, 16));
                for a in 0..A {
                    dots[a] = _mm256_add_epi32(dots[a], _mm256_madd_epi16(sub[a], scales));
                }
            }
            let mut mins = [_mm256_setzero_si256(); A];
            for p in 0..4 {
                let m = _mm256_cvtepu8_epi16(_mm_loadu_si128(
                    block.add(MINS_AT + 2 * GROUP_ROWS * p).cast(),
                ));
                for a in 0..A {
                    let pair = x[a].sums.as_ptr().add(s * 8 + 2 * p).cast::<i32>();
                    let sums = _mm256_set1_epi32(pair.read_unaligned());
                    mins[a] = _mm256_add_epi32(mins[a], _mm256_madd_epi16(m, sums));
                }
            }
            let d = _mm256_cvtph_ps(_mm_loadu_si128(block.add(D_AT).cast()));
            let dmin = _mm256_cvtph_ps(_mm_loadu_si128(block.add(DMIN_AT).cast()));
            for a in 0..A {
                let dx = _mm256_set1_ps(*x[a].scales.get_unchecked(s));
                let dots = _mm256_cvtepi32_ps(dots[a]);
                acc[a] = _mm256_fmadd_ps(dots, _mm256_mul_ps(d, dx), acc[a]);
                let mins = _mm256_cvtepi32_ps(mins[a]);
                acc[a] = _mm256_fnmadd_ps(mins, _mm256_mul_ps(dmin, dx), acc[a]);
            }
        }
        let mut out = [[0f32; GROUP_ROWS]; A];
        for a in 0..A {
            _mm256_storeu_ps(out[a].as_mut_ptr(), acc[a]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::interleaved::test_data::{as_bytes, assert_each_near, random};
    use crate::kernels::interleaved::BAND_GROUPS;
    use candle_core::quantized::k_quants::{BlockQ4K, BlockQ8K, GgmlType};

    #[test]
    fn activations_quantize_as_candles_q8k_blocks() {
        let x = random(3 * 512, 5);
        let ours = Activations::quantize(&x, 512);
        let mut candle = vec![BlockQ8K::zeros(); x.len() / SUPER_BLOCK];
        BlockQ8K::from_float(&x, &mut candle);
        // ggml's `block_q8_K`: f32 d, 256 int8 quants, 16 i16 sums of 16 quants.
        let bytes = as_bytes(&candle);
        assert_eq!(bytes.len(), candle.len() * (4 + SUPER_BLOCK + 32));
        for (s, block) in bytes.chunks_exact(4 + SUPER_BLOCK + 32).enumerate() {
            let d = f32::from_le_bytes(block[..4].try_into().unwrap());
            assert_eq!(ours.scales[s], d);
            let quants: Vec<i8> = block[4..4 + SUPER_BLOCK].iter().map(|&q| q as i8).collect();
            assert_eq!(
                &ours.quants[s * SUPER_BLOCK..(s + 1) * SUPER_BLOCK],
                &quants[..]
            );
            let sums = &block[4 + SUPER_BLOCK..];
            for j in 0..8 {
                let sum = |i: usize| i32::from(i16::from_le_bytes([sums[2 * i], sums[2 * i + 1]]));
                assert_eq!(i32::from(ours.sums[s * 8 + j]), sum(2 * j) + sum(2 * j + 1));
            }
        }
    }

    #[test]
    fn every_instruction_set_equals_candles_block_dot() {
        // Weight rows that fill neither a group nor a band; activation rows that fill no
        // tile, from decoding's one to a prefill's.
        let (n, k) = (GROUP_ROWS * BAND_GROUPS + 13, 768);
        let mut wblocks = vec![BlockQ4K::zeros(); n * k / SUPER_BLOCK];
        BlockQ4K::from_float(&random(n * k, 1), &mut wblocks);
        let weights = interleave(as_bytes(&wblocks), n, k);
        for m in [1, 2, 7, 21] {
            let x = random(m * k, 2 + m as u32);
            let mut xblocks = vec![BlockQ8K::zeros(); m * k / SUPER_BLOCK];
            BlockQ8K::from_float(&x, &mut xblocks);
            let acts = Activations::quantize(&x, k);
            for isa in Isa::available() {
                let mut out = vec![f32::NAN; m * n];
                matmul(isa, &weights, &acts, &mut out);
                assert_each_near(&out, n, &format!("{isa:?}, m {m}"), |i, j| {
                    let xb = &xblocks[i * k / SUPER_BLOCK..(i + 1) * k / SUPER_BLOCK];
                    let wb = &wblocks[j * k / SUPER_BLOCK..(j + 1) * k / SUPER_BLOCK];
                    BlockQ4K::vec_dot(k, wb, xb)
                });
            }
        }
    }
}
