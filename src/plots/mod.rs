//! What the replay and simulator plots share: the embedded font, the palette, and the
//! gating trace ([`gating_trace`]), drawn the same way from both front ends' step records;
//! the cache overlay of a step ([`overlay`]) and the contact sheet of overlays
//! ([`contact_sheet`]).

pub mod contact_sheet;
pub mod gating_trace;
pub mod overlay;

use std::sync::Once;

use plotters::chart::{ChartContext, SeriesLabelPosition};
use plotters::coord::CoordTranslate;
use plotters::prelude::{Color, DrawingBackend, BLACK, WHITE};
use plotters::style::{FontStyle, RGBColor};

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
pub const SANS: &str = "sans-serif";

pub const FULL_COLOR: RGBColor = RGBColor(150, 150, 150);
pub const GATED_COLOR: RGBColor = RGBColor(31, 119, 180);
pub const GATE_COLOR: RGBColor = RGBColor(214, 39, 40);
pub const CACHE_COLOR: RGBColor = RGBColor(148, 103, 189);

pub type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;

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
