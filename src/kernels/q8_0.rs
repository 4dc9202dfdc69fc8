//! Q8_0 products of our own, the way llama.cpp runs them: the activations quantized to Q8_0
//! once per product, integer dot products on the 32-weight blocks, the blocks' scales applied
//! in f32. A tile of four weight rows shares each activation load, and up to four activation
//! rows share each weight load; the weights' f16 scales are converted in registers. With
//! AVX512-VNNI a 512-bit `vpdpbusd` takes two blocks at once. Decoding's rows take it (candle's
//! block dot paid a call, a run-time feature check and a `half` call per block: 3x the
//! bandwidth bound); a prefill's take the banded f32 GEMM ([`super::blocks`]).

use half::f16;
use rayon::prelude::*;

use super::cpu::{features, Vnni};

/// Weights per block.
pub const BLOCK: usize = 32;
/// Bytes per block: the f16 scale, then 32 int8 weights (ggml's `block_q8_0`).
pub const BLOCK_BYTES: usize = 34;
/// Weight rows per tile: the activation block loaded once serves four of them.
const TILE_ROWS: usize = 4;
/// Activation rows per tile: the weight block loaded once serves up to four of them (two in
/// 256-bit registers, of which there are only 16).
const TILE_COLS: usize = 4;
/// Weight rows per task: a 1024-wide layer still splits 16 ways.
const BAND_ROWS: usize = 64;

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
    /// `vpdpbusd` on 512-bit registers, two blocks at once (its 256-bit form for an odd
    /// number of blocks).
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

/// `out = x W^T`: `weights` holds `n` rows of `k` weights in Q8_0 blocks, `x` `m` rows,
/// `out` is `[m, n]`. Bands of weight rows run in parallel on rayon's pool, each writing its
/// own slice of the product laid out `[n, m]`: decoding's single row is `out` itself, more
/// rows are transposed into it after.
pub fn matmul(isa: Isa, weights: &[u8], n: usize, x: &Activations, out: &mut [f32]) {
    let (m, row_bytes) = (x.rows(), x.blocks * BLOCK_BYTES);
    assert_eq!(weights.len(), n * row_bytes, "Q8_0 weights of {n} rows");
    assert_eq!(out.len(), m * n, "[{m}, {n}] output");
    let by_weight_row = |dst: &mut [f32]| {
        dst.par_chunks_mut(BAND_ROWS * m)
            .zip(weights.par_chunks(BAND_ROWS * row_bytes))
            .for_each(|(dst, band)| band_product(isa, band, row_bytes, x, dst));
    };
    if m == 1 {
        return by_weight_row(out);
    }
    let mut transposed = vec![0f32; m * n];
    by_weight_row(&mut transposed);
    for (j, column) in transposed.chunks_exact(m).enumerate() {
        for (i, &v) in column.iter().enumerate() {
            out[i * n + j] = v;
        }
    }
}

/// A band of weight rows against every activation row (decoding's few: all of them stay in
/// L1 beside the band), into `dst` laid out `[rows, m]`.
fn band_product(isa: Isa, band: &[u8], row_bytes: usize, x: &Activations, dst: &mut [f32]) {
    let m = x.rows();
    for (quad, bytes) in band.chunks(TILE_ROWS * row_bytes).enumerate() {
        let mut rows: [&[u8]; TILE_ROWS] = [&[]; TILE_ROWS];
        let mut count = 0;
        for (slot, row) in rows.iter_mut().zip(bytes.chunks_exact(row_bytes)) {
            *slot = row;
            count += 1;
        }
        let w = &rows[..count];
        for i in (0..m).step_by(TILE_COLS) {
            let cols = (m - i).min(TILE_COLS);
            let group: [Row; TILE_COLS] = std::array::from_fn(|c| x.row(i + c.min(cols - 1)));
            let dots = tile(isa, w, &group[..cols]);
            for (r, row_dots) in dots.iter().enumerate().take(w.len()) {
                let first = (quad * TILE_ROWS + r) * m + i;
                dst[first..first + cols].copy_from_slice(&row_dots[..cols]);
            }
        }
    }
}

/// The dot products of up to four weight rows with up to four activation rows.
fn tile(isa: Isa, w: &[&[u8]], x: &[Row]) -> [[f32; TILE_COLS]; TILE_ROWS] {
    if w.len() < TILE_ROWS {
        // The band's last rows, one at a time.
        let mut out = [[0f32; TILE_COLS]; TILE_ROWS];
        for (r, row) in w.iter().enumerate() {
            out[r] = dots(isa, std::slice::from_ref(row), x)[0];
        }
        return out;
    }
    dots(isa, w, x)
}

/// Four weight rows' dots, or one's, on the chosen instruction set.
fn dots(isa: Isa, w: &[&[u8]], x: &[Row]) -> [[f32; TILE_COLS]; TILE_ROWS] {
    #[cfg(target_arch = "x86_64")]
    {
        let even_blocks = x[0].scales.len().is_multiple_of(2);
        // SAFETY: `Isa::best` chose the instruction set from the CPU's features.
        unsafe {
            match isa {
                Isa::Portable => {}
                Isa::Avx512Vnni if even_blocks => return x86::tile_zmm(w, x),
                Isa::Avx2 => return x86::tile_ymm(x86::Ymm::Avx2, w, x),
                Isa::Avx512Vnni => return x86::tile_ymm(x86::Ymm::Vnni512, w, x),
                Isa::AvxVnni => return x86::tile_ymm(x86::Ymm::AvxVnni, w, x),
            }
        }
    }
    let mut out = [[0f32; TILE_COLS]; TILE_ROWS];
    for (r, w) in w.iter().enumerate() {
        for (c, x) in x.iter().enumerate() {
            out[r][c] = dot_portable(w, *x);
        }
    }
    out
}

/// A smaller tile's dots in the full tile's shape; the rows and columns past them unread.
fn widen<const R: usize, const C: usize>(d: [[f32; C]; R]) -> [[f32; TILE_COLS]; TILE_ROWS] {
    let mut out = [[0f32; TILE_COLS]; TILE_ROWS];
    for (o, d) in out.iter_mut().zip(d) {
        o[..C].copy_from_slice(&d);
    }
    out
}

fn dot_portable(w: &[u8], x: Row) -> f32 {
    let mut sum = 0f32;
    for (b, block) in w.chunks_exact(BLOCK_BYTES).enumerate() {
        let scale = f16::from_le_bytes([block[0], block[1]]).to_f32();
        let q = &x.quants[b * BLOCK..(b + 1) * BLOCK];
        let dot: i32 = block[2..]
            .iter()
            .zip(q)
            .map(|(&w, &x)| i32::from(w as i8) * i32::from(x))
            .sum();
        sum += dot as f32 * (scale * x.scales[b]);
    }
    sum
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{widen, Row, BLOCK, BLOCK_BYTES, TILE_COLS, TILE_ROWS};

    type Tile = [[f32; TILE_COLS]; TILE_ROWS];

    /// One tile's body for one encoding of the block dot product (`$dot`: 32 unsigned by
    /// 32 signed bytes into 8 i32 sums of four).
    macro_rules! tile_kernel {
        ($name:ident, $features:literal, $dot:ident) => {
            #[target_feature(enable = $features)]
            pub unsafe fn $name<const R: usize, const C: usize>(
                w: &[&[u8]],
                x: &[Row],
            ) -> [[f32; C]; R] {
                let blocks = x[0].scales.len();
                let mut acc = [[_mm256_setzero_ps(); C]; R];
                for b in 0..blocks {
                    let mut xq = [_mm256_setzero_si256(); C];
                    let mut xd = [0f32; C];
                    for c in 0..C {
                        xq[c] = _mm256_loadu_si256(x[c].quants.as_ptr().add(b * BLOCK).cast());
                        xd[c] = x[c].scales[b];
                    }
                    for r in 0..R {
                        let block = w[r].as_ptr().add(b * BLOCK_BYTES);
                        let scale = f16_to_f32(block.cast::<u16>().read_unaligned());
                        let wq = _mm256_loadu_si256(block.add(2).cast());
                        // |w| unsigned and x with w's sign: the signed product as the
                        // unsigned-by-signed instructions take it.
                        let magnitude = _mm256_sign_epi8(wq, wq);
                        for c in 0..C {
                            let signed = _mm256_sign_epi8(xq[c], wq);
                            let sums = _mm256_cvtepi32_ps($dot(magnitude, signed));
                            let d = _mm256_set1_ps(scale * xd[c]);
                            acc[r][c] = _mm256_fmadd_ps(sums, d, acc[r][c]);
                        }
                    }
                }
                let mut out = [[0f32; C]; R];
                for r in 0..R {
                    for c in 0..C {
                        out[r][c] = horizontal_sum(acc[r][c]);
                    }
                }
                out
            }
        };
    }

    /// The 256-bit encodings of the block dot product.
    #[derive(Clone, Copy)]
    pub enum Ymm {
        Avx2,
        Vnni512,
        AvxVnni,
    }

    /// Up to four weight rows by up to four activation rows, two activation rows at a time.
    ///
    /// # Safety
    /// The CPU has the features of `ymm`.
    pub unsafe fn tile_ymm(ymm: Ymm, w: &[&[u8]], x: &[Row]) -> Tile {
        let mut out = [[0f32; TILE_COLS]; TILE_ROWS];
        for (p, pair) in x.chunks(2).enumerate() {
            let dots = match (ymm, w.len() == TILE_ROWS, pair.len() == 2) {
                (Ymm::Avx2, true, true) => widen(tile_avx2::<4, 2>(w, pair)),
                (Ymm::Avx2, true, false) => widen(tile_avx2::<4, 1>(w, pair)),
                (Ymm::Avx2, false, true) => widen(tile_avx2::<1, 2>(w, pair)),
                (Ymm::Avx2, false, false) => widen(tile_avx2::<1, 1>(w, pair)),
                (Ymm::Vnni512, true, true) => widen(tile_vnni512::<4, 2>(w, pair)),
                (Ymm::Vnni512, true, false) => widen(tile_vnni512::<4, 1>(w, pair)),
                (Ymm::Vnni512, false, true) => widen(tile_vnni512::<1, 2>(w, pair)),
                (Ymm::Vnni512, false, false) => widen(tile_vnni512::<1, 1>(w, pair)),
                (Ymm::AvxVnni, true, true) => widen(tile_avxvnni::<4, 2>(w, pair)),
                (Ymm::AvxVnni, true, false) => widen(tile_avxvnni::<4, 1>(w, pair)),
                (Ymm::AvxVnni, false, true) => widen(tile_avxvnni::<1, 2>(w, pair)),
                (Ymm::AvxVnni, false, false) => widen(tile_avxvnni::<1, 1>(w, pair)),
            };
            for (o, d) in out.iter_mut().zip(dots) {
                o[2 * p..2 * p + pair.len()].copy_from_slice(&d[..pair.len()]);
            }
        }
        out
    }

    /// Up to four weight rows by up to four activation rows on 512-bit registers.
    ///
    /// # Safety
    /// The CPU has AVX512-VNNI (with BW and VL); the rows hold an even number of blocks.
    pub unsafe fn tile_zmm(w: &[&[u8]], x: &[Row]) -> Tile {
        match (w.len() == TILE_ROWS, x.len()) {
            (true, 4) => widen(tile_vnni_zmm::<4, 4>(w, x)),
            (true, 3) => widen(tile_vnni_zmm::<4, 3>(w, x)),
            (true, 2) => widen(tile_vnni_zmm::<4, 2>(w, x)),
            (true, _) => widen(tile_vnni_zmm::<4, 1>(w, x)),
            (false, 4) => widen(tile_vnni_zmm::<1, 4>(w, x)),
            (false, 3) => widen(tile_vnni_zmm::<1, 3>(w, x)),
            (false, 2) => widen(tile_vnni_zmm::<1, 2>(w, x)),
            (false, _) => widen(tile_vnni_zmm::<1, 1>(w, x)),
        }
    }

    /// Two blocks per instruction: the weights' two blocks joined in one register (they are
    /// 34 bytes apart in memory, the activations' 32), each half scaled by its own blocks.
    /// AVX-512 has no `vpsignb`: the activations take the weights' signs by a masked negation.
    #[target_feature(enable = "avx2,fma,f16c,avx512f,avx512bw,avx512dq,avx512vl,avx512vnni")]
    unsafe fn tile_vnni_zmm<const R: usize, const C: usize>(
        w: &[&[u8]],
        x: &[Row],
    ) -> [[f32; C]; R] {
        let pairs = x[0].scales.len() / 2;
        let zero = _mm512_setzero_si512();
        let mut acc = [[_mm512_setzero_ps(); C]; R];
        for p in 0..pairs {
            let b = 2 * p;
            let mut xq = [zero; C];
            let mut xd = [_mm512_setzero_ps(); C];
            for c in 0..C {
                xq[c] = _mm512_loadu_si512(x[c].quants.as_ptr().add(b * BLOCK).cast());
                xd[c] = halves(x[c].scales[b], x[c].scales[b + 1]);
            }
            for r in 0..R {
                let first = w[r].as_ptr().add(b * BLOCK_BYTES);
                let second = first.add(BLOCK_BYTES);
                let wq = _mm512_inserti64x4(
                    _mm512_castsi256_si512(_mm256_loadu_si256(first.add(2).cast())),
                    _mm256_loadu_si256(second.add(2).cast()),
                    1,
                );
                let negative = _mm512_movepi8_mask(wq);
                let magnitude = _mm512_abs_epi8(wq);
                let wd = halves(
                    f16_to_f32(first.cast::<u16>().read_unaligned()),
                    f16_to_f32(second.cast::<u16>().read_unaligned()),
                );
                for c in 0..C {
                    let signed = _mm512_mask_sub_epi8(xq[c], negative, zero, xq[c]);
                    let sums = _mm512_cvtepi32_ps(_mm512_dpbusd_epi32(zero, magnitude, signed));
                    acc[r][c] = _mm512_fmadd_ps(sums, _mm512_mul_ps(wd, xd[c]), acc[r][c]);
                }
            }
        }
        let mut out = [[0f32; C]; R];
        for r in 0..R {
            for c in 0..C {
                out[r][c] = _mm512_reduce_add_ps(acc[r][c]);
            }
        }
        out
    }

    /// `a` in the low eight lanes, `b` in the high eight.
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn halves(a: f32, b: f32) -> __m512 {
        _mm512_insertf32x8(_mm512_set1_ps(a), _mm256_set1_ps(b), 1)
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
    fn dot_maddubs(u: __m256i, s: __m256i) -> __m256i {
        // No saturation: |w| <= 127, so a pair's sum is at most 2 * 127 * 127 < 2^15.
        _mm256_madd_epi16(_mm256_maddubs_epi16(u, s), _mm256_set1_epi16(1))
    }

    #[inline]
    #[target_feature(enable = "avx512vnni,avx512vl")]
    fn dot_vnni512(u: __m256i, s: __m256i) -> __m256i {
        _mm256_dpbusd_epi32(_mm256_setzero_si256(), u, s)
    }

    #[inline]
    #[target_feature(enable = "avxvnni")]
    fn dot_avxvnni(u: __m256i, s: __m256i) -> __m256i {
        _mm256_dpbusd_avx_epi32(_mm256_setzero_si256(), u, s)
    }

    #[inline]
    #[target_feature(enable = "f16c")]
    fn f16_to_f32(bits: u16) -> f32 {
        _mm_cvtss_f32(_mm_cvtph_ps(_mm_cvtsi32_si128(i32::from(bits))))
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn horizontal_sum(v: __m256) -> f32 {
        let pairs = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let pairs = _mm_add_ps(pairs, _mm_movehl_ps(pairs, pairs));
        _mm_cvtss_f32(_mm_add_ss(pairs, _mm_movehdup_ps(pairs)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::blocks::PREFILL_ROWS;
    use candle_core::quantized::k_quants::{BlockQ8_0, GgmlType};

    fn random(len: usize, seed: u32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(2_654_435_761).max(1);
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                (state as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// candle's Q8_0 blocks of `w`.
    fn blocks(w: &[f32]) -> Vec<BlockQ8_0> {
        let mut blocks = vec![BlockQ8_0::zeros(); w.len() / BLOCK];
        BlockQ8_0::from_float(w, &mut blocks);
        blocks
    }

    fn as_bytes(blocks: &[BlockQ8_0]) -> &[u8] {
        // SAFETY: `BlockQ8_0` is ggml's `repr(C)` block of 34 bytes.
        unsafe { std::slice::from_raw_parts(blocks.as_ptr().cast(), blocks.len() * BLOCK_BYTES) }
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
        // Weight rows that fill neither a band nor a tile; activation rows that fill no
        // tile of four nor pair, up to the most a product takes here (a prefill's rows take
        // the banded GEMM).
        let (n, k) = (BAND_ROWS + 7, 256);
        let wblocks = blocks(&random(n * k, 1));
        for m in [1, 2, 7, PREFILL_ROWS - 1] {
            let x = random(m * k, 2 + m as u32);
            let xblocks = blocks(&x);
            let acts = Activations::quantize(&x, k);
            for isa in Isa::available() {
                let mut out = vec![0f32; m * n];
                matmul(isa, as_bytes(&wblocks), n, &acts, &mut out);
                for i in 0..m {
                    for j in 0..n {
                        let xb = &xblocks[i * k / BLOCK..(i + 1) * k / BLOCK];
                        let wb = &wblocks[j * k / BLOCK..(j + 1) * k / BLOCK];
                        let candle = BlockQ8_0::vec_dot(k, wb, xb);
                        let ours = out[i * n + j];
                        assert!(
                            (ours - candle).abs() <= 1e-5 * candle.abs().max(1.0),
                            "{isa:?}, m {m}, [{i}, {j}]: {ours} vs {candle}"
                        );
                    }
                }
            }
        }
    }
}
