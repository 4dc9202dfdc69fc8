//! A contact sheet: tiles of overlays in a grid under a title, each framed in its
//! colour (why it is there) with a few lines of text under it. Replay makes one per run from
//! the steps where the gate fired or the run's tokens differed from full inference's.

use anyhow::{ensure, Result};
use image::{imageops, Rgb, RgbImage};
use plotters::style::RGBColor;

use super::overlay::draw_lines;

pub const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
/// Around the sheet and between tiles.
pub const PAD: u32 = 8;
/// The title's band.
pub const HEADER: u32 = 44;
/// A tile's frame, in its colour.
pub const BORDER: u32 = 3;
const LINE: u32 = 16;
/// The sheet is about this wide at most (one column at least).
const MAX_WIDTH: u32 = 2000;

pub struct Tile {
    pub overlay: RgbImage,
    /// The frame's colour, never the background's.
    pub border: Rgb<u8>,
    pub lines: Vec<(String, RGBColor)>,
}

/// Where the tiles go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub columns: u32,
    pub rows: u32,
    pub tile: (u32, u32),
}

impl Layout {
    /// `n` tiles of overlays `overlay` in size, with `lines` lines of text each.
    pub fn of(n: usize, overlay: (u32, u32), lines: u32) -> Self {
        let tile = (
            overlay.0 + 2 * BORDER,
            overlay.1 + 2 * BORDER + lines * LINE + 4,
        );
        let columns = (MAX_WIDTH / (tile.0 + PAD)).clamp(1, n.max(1) as u32);
        Self {
            columns,
            rows: (n as u32).div_ceil(columns),
            tile,
        }
    }

    pub fn size(&self) -> (u32, u32) {
        (
            PAD + self.columns * (self.tile.0 + PAD),
            HEADER + self.rows * (self.tile.1 + PAD),
        )
    }

    /// Tile `i`'s top-left corner: a pixel of its frame.
    pub fn origin(&self, i: usize) -> (u32, u32) {
        let (c, r) = (i as u32 % self.columns, i as u32 / self.columns);
        (
            PAD + c * (self.tile.0 + PAD),
            HEADER + r * (self.tile.1 + PAD),
        )
    }
}

/// The sheet of `tiles` (overlays of one size, the same number of lines each) under the
/// `title` lines.
pub fn render(title: &[(String, RGBColor)], tiles: &[Tile]) -> Result<RgbImage> {
    let overlay = tiles.first().map_or((0, 0), |t| t.overlay.dimensions());
    let lines = tiles.first().map_or(0, |t| t.lines.len() as u32);
    ensure!(
        tiles
            .iter()
            .all(|t| t.overlay.dimensions() == overlay && t.lines.len() as u32 == lines),
        "a contact sheet's tiles must be of one size"
    );
    let layout = Layout::of(tiles.len(), overlay, lines);
    let (w, h) = layout.size();
    let mut sheet = RgbImage::from_pixel(w.max(600), h, BACKGROUND);
    draw_lines(&mut sheet, (PAD, 6), title)?;
    for (i, tile) in tiles.iter().enumerate() {
        let (x, y) = layout.origin(i);
        let framed =
            RgbImage::from_pixel(overlay.0 + 2 * BORDER, overlay.1 + 2 * BORDER, tile.border);
        imageops::replace(&mut sheet, &framed, i64::from(x), i64::from(y));
        imageops::replace(
            &mut sheet,
            &tile.overlay,
            i64::from(x + BORDER),
            i64::from(y + BORDER),
        );
        draw_lines(&mut sheet, (x, y + overlay.1 + 2 * BORDER + 2), &tile.lines)?;
    }
    Ok(sheet)
}

#[cfg(test)]
mod tests {
    use super::*;

    const RED: Rgb<u8> = Rgb([214, 39, 40]);

    fn tile(k: u8) -> Tile {
        Tile {
            overlay: RgbImage::from_pixel(400, 90, Rgb([k, 60, 60])),
            border: RED,
            lines: vec![(format!("tile {k}"), RGBColor(0, 0, 0))],
        }
    }

    #[test]
    fn each_tile_sits_in_its_slot_and_the_rest_stay_blank() {
        let tiles: Vec<Tile> = (0..5).map(tile).collect();
        let sheet = render(&[("five tiles".into(), RGBColor(0, 0, 0))], &tiles).unwrap();
        let layout = Layout::of(5, (400, 90), 1);
        assert_eq!((layout.columns, layout.rows), (4, 2));
        assert_eq!(sheet.dimensions(), layout.size());
        let filled = (0..layout.columns * layout.rows)
            .filter(|&i| {
                let (x, y) = layout.origin(i as usize);
                *sheet.get_pixel(x, y) == RED
            })
            .count();
        assert_eq!(filled, 5);
        let (x, y) = layout.origin(3);
        assert_eq!(sheet.get_pixel(x + BORDER, y + BORDER).0, [3, 60, 60]);
    }

    #[test]
    fn no_tiles_is_a_title_alone() {
        let sheet = render(&[("nothing to show".into(), RGBColor(0, 0, 0))], &[]).unwrap();
        assert_eq!(sheet.height(), HEADER);
    }
}
