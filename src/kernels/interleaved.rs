//! What the interleaved block types ([`super::q8_0`], [`super::q4k`]) share: eight weight
//! rows to a group, one lane of a 256-bit register each, and the product's driver, bands of
//! groups in parallel on rayon's pool, tiles of up to four activation rows within a band.

use rayon::prelude::*;

use super::SharedOut;

/// Weight rows interleaved together.
pub const GROUP_ROWS: usize = 8;
/// Activation rows per tile: four accumulators of each kind fit the 16 registers.
pub const TILE_ROWS: usize = 4;
/// Groups per task: a 1024-wide layer still splits 16 ways.
pub const BAND_GROUPS: usize = 8;

/// A tile's dots: `[activation row][weight row of the group]`.
pub type Dots = [[f32; GROUP_ROWS]; TILE_ROWS];

/// `[rows, cols]` weights in ggml blocks, every eight rows' blocks over the same columns
/// interleaved into one group block (its layout the block type's own). The same bytes
/// rearranged: the only copy of the weights.
pub struct Groups {
    bytes: Vec<u8>,
    rows: usize,
    cols: usize,
    group_bytes: usize,
}

/// A ggml block type as the groups hold it.
pub struct Layout {
    /// Weights of a ggml block.
    pub block_weights: usize,
    /// Bytes of a ggml block.
    pub block_bytes: usize,
    /// Bytes of eight rows' blocks interleaved.
    pub group_block_bytes: usize,
}

impl Groups {
    /// From `rows` rows of blocks as ggml lays them out: `place(block, r, out)` writes row
    /// `r`'s ggml block into its group block `out`. A last group short of eight rows is
    /// padded with zero blocks (their dots are zero, never written out).
    pub fn interleave(
        blocks: &[u8],
        rows: usize,
        cols: usize,
        layout: &Layout,
        place: impl Fn(&[u8], usize, &mut [u8]) + Sync,
    ) -> Self {
        let row_blocks = cols / layout.block_weights;
        assert_eq!(
            blocks.len(),
            rows * row_blocks * layout.block_bytes,
            "[{rows}, {cols}] blocks"
        );
        let group_bytes = row_blocks * layout.group_block_bytes;
        let mut bytes = vec![0u8; rows.div_ceil(GROUP_ROWS) * group_bytes];
        bytes
            .par_chunks_mut(group_bytes)
            .enumerate()
            .for_each(|(g, group)| {
                for (b, out) in group.chunks_exact_mut(layout.group_block_bytes).enumerate() {
                    for r in 0..GROUP_ROWS.min(rows - g * GROUP_ROWS) {
                        let at = ((g * GROUP_ROWS + r) * row_blocks + b) * layout.block_bytes;
                        place(&blocks[at..at + layout.block_bytes], r, out);
                    }
                }
            });
        Self {
            bytes,
            rows,
            cols,
            group_bytes,
        }
    }

    pub fn size_in_bytes(&self) -> usize {
        self.bytes.len()
    }

    /// `(rows, cols)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Bytes of one group of eight rows.
    pub fn group_bytes(&self) -> usize {
        self.group_bytes
    }

    /// Every group's bytes, in order.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// `out = x W^T`, `out` `[m, rows]`: `row(i)` is activation row `i`, and `tile(group,
    /// rows)` gives a group's dots with up to four rows. Each band writes its own columns of
    /// every output row; within a band a group's weights stay in cache while every tile
    /// passes them.
    pub fn matmul<R: Copy + Send + Sync>(
        &self,
        m: usize,
        row: impl Fn(usize) -> R + Sync,
        tile: impl Fn(&[u8], &[R]) -> Dots + Sync,
        out: &mut [f32],
    ) {
        let (n, group_bytes) = (self.rows, self.group_bytes);
        assert_eq!(out.len(), m * n, "[{m}, {n}] output");
        let dst = SharedOut(out.as_mut_ptr());
        self.bytes
            .par_chunks(BAND_GROUPS * group_bytes)
            .enumerate()
            .for_each(|(band, groups)| {
                for (i, group) in groups.chunks_exact(group_bytes).enumerate() {
                    let g = band * BAND_GROUPS + i;
                    let columns = (n - g * GROUP_ROWS).min(GROUP_ROWS);
                    for first in (0..m).step_by(TILE_ROWS) {
                        let rows = (m - first).min(TILE_ROWS);
                        let x: [R; TILE_ROWS] =
                            std::array::from_fn(|t| row(first + t.min(rows - 1)));
                        let dots = tile(group, &x[..rows]);
                        for (t, dots) in dots.iter().enumerate().take(rows) {
                            // SAFETY: row `first + t` of `out` ([m, n]) at this group's
                            // columns, which only this band writes.
                            let at =
                                unsafe { dst.slice((first + t) * n + g * GROUP_ROWS, columns) };
                            at.copy_from_slice(&dots[..columns]);
                        }
                    }
                }
            });
    }
}

/// A tile of `A` activation rows' dots in the full tile's shape.
pub fn widen<const A: usize>(d: [[f32; GROUP_ROWS]; A]) -> Dots {
    let mut out = [[0f32; GROUP_ROWS]; TILE_ROWS];
    out[..A].copy_from_slice(&d);
    out
}

/// A tile from a kernel generic over its activation rows (1 to 4): `by_rows!(tile, group,
/// x)` calls `tile::<A>` for `A = x.len()`, in `unsafe` (the caller checked the CPU's
/// features and the widths).
macro_rules! by_rows {
    ($($tile:ident)::+, $group:expr, $x:expr) => {{
        use $crate::kernels::interleaved::widen;
        let (group, x) = ($group, $x);
        // SAFETY: see the macro's callers: the instruction set is the CPU's, and `group`
        // holds as many blocks as every row of `x`.
        unsafe {
            match x.len() {
                4 => widen($($tile)::+::<4>(group, x)),
                3 => widen($($tile)::+::<3>(group, x)),
                2 => widen($($tile)::+::<2>(group, x)),
                _ => widen($($tile)::+::<1>(group, x)),
            }
        }
    }};
}
pub(super) use by_rows;

/// A tile one activation row at a time (the portable kernels).
pub fn tile_by_row<R: Copy>(x: &[R], dots: impl Fn(R) -> [f32; GROUP_ROWS]) -> Dots {
    let mut out = [[0f32; GROUP_ROWS]; TILE_ROWS];
    for (o, &x) in out.iter_mut().zip(x) {
        *o = dots(x);
    }
    out
}

/// Test data for the block kernels.
#[cfg(test)]
pub mod test_data {
    /// `len` values in [-1, 1] from a xorshift of `seed`.
    pub fn random(len: usize, seed: u32) -> Vec<f32> {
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

    /// ggml's blocks as their bytes.
    pub fn as_bytes<T>(blocks: &[T]) -> &[u8] {
        // SAFETY: ggml's blocks are plain `repr(C)` bytes.
        unsafe { std::slice::from_raw_parts(blocks.as_ptr().cast(), std::mem::size_of_val(blocks)) }
    }

    /// Every value of `out` (`[m, n]`) within 1e-5 of `reference(i, j)`, relative where it is
    /// larger than 1.
    pub fn assert_each_near(
        out: &[f32],
        n: usize,
        what: &str,
        reference: impl Fn(usize, usize) -> f32,
    ) {
        for (at, &ours) in out.iter().enumerate() {
            let (i, j) = (at / n, at % n);
            let expected = reference(i, j);
            assert!(
                (ours - expected).abs() <= 1e-5 * expected.abs().max(1.0),
                "{what}, [{i}, {j}]: {ours} vs {expected}"
            );
        }
    }
}
