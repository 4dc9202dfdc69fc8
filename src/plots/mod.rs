//! What the replay and simulator plots share: the embedded font, the palette, and the
//! gating trace ([`gating_trace`]), drawn the same way from both front ends' step records;
//! the cache overlay of a step ([`overlay`]) and the contact sheet of overlays
//! ([`contact_sheet`]).

pub mod contact_sheet;
pub mod gating_trace;
pub mod libero;
pub mod overlay;

use std::ops::Range;
use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Context, Result};

use plotters::chart::{ChartBuilder, ChartContext, SeriesLabelPosition};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::{CoordTranslate, Shift};
use plotters::prelude::{
    BitMapBackend, Cartesian2d, Color, DrawingArea, DrawingBackend, IntoDrawingArea, BLACK,
    TRANSPARENT, WHITE,
};
use plotters::style::{FontStyle, RGBColor};

use crate::policy::CacheMode;

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
pub const SANS: &str = "sans-serif";

pub const FULL_COLOR: RGBColor = RGBColor(150, 150, 150);
pub const GATED_COLOR: RGBColor = RGBColor(31, 119, 180);
pub const GATE_COLOR: RGBColor = RGBColor(214, 39, 40);
pub const CACHE_COLOR: RGBColor = RGBColor(148, 103, 189);
/// Gated runs side by side (one per θ_m), the first in the gated colour.
pub const GATED_COLORS: [RGBColor; 5] = [
    GATED_COLOR,
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(188, 189, 34),
];

/// Full grey, VLA-Cache purple, each gated run its own colour (`gated` counts those drawn).
pub fn mode_color(mode: Option<CacheMode>, gated: &mut usize) -> RGBColor {
    match mode {
        Some(CacheMode::Full) | None => FULL_COLOR,
        Some(CacheMode::VlaCache) => CACHE_COLOR,
        Some(CacheMode::Gated) => {
            *gated += 1;
            GATED_COLORS[(*gated - 1) % GATED_COLORS.len()]
        }
    }
}

pub type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Draws a `w` x `h` picture with `draw` and writes it as a PNG at `path`.
pub fn save_png(path: &Path, (w, h): (u32, u32), draw: impl Fn(&Area) -> DrawResult) -> Result<()> {
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        draw(&root).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        root.present()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    }
    image::RgbImage::from_raw(w, h, buf)
        .context("plot buffer size")?
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Registers the embedded font once, so plots have text without a system font.
pub fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is embedded and known to parse; a failure would only lose the labels.
        if plotters::style::register_font(SANS, FontStyle::Normal, FONT).is_err() {
            tracing::warn!("the embedded plot font did not load; plots will have no text");
        }
    });
}

/// An accuracy-against-compute chart: the frame replay's and the simulator's share, TFLOPs
/// per step as a percentage of full across (`x`), `y_desc` up (`y`), on a white `root`.
pub fn compute_chart<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    caption: &str,
    (x, y): (Range<f64>, Range<f64>),
    y_desc: &str,
) -> Result<
    ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    Box<dyn std::error::Error>,
>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(root)
        .caption(caption, (SANS, 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .x_desc("TFLOPs per step, % of full (prefill, VLA-Cache convention)")
        .y_desc(y_desc)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(TRANSPARENT)
        .label_style((SANS, 14))
        .draw()?;
    Ok(chart)
}

/// The legend every plot draws: the series' labels in a white box at `position`.
pub fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .label_font((SANS, 13))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK.mix(0.4))
        .draw()?;
    Ok(())
}
