//! The cache overlay of one step: the frames as the model saw them (after the pipeline's
//! resize and crop, at the tower's input size), scaled up by an integer factor, the reused
//! patches tinted (deeper the more steps in a row they have been reused), the task-relevant
//! patches outlined, and a strip with the step, the margin against θ_m, the margin gate's
//! decision and the cache state. OpenVLA-OFT's two cameras sit side by side. A pure
//! function of the step (no ROS): replay writes it to its bag; a node can publish it.

use anyhow::{anyhow, ensure, Result};
use image::{Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::RGBColor;

use super::{register_font, SANS};
use crate::policy::{CacheMode, CacheState, StepReport};

/// Reused patches are blended toward this.
pub const TINT: Rgb<u8> = Rgb([255, 0, 170]);
/// Task-relevant patches' outline.
pub const OUTLINE: Rgb<u8> = Rgb([255, 215, 0]);
/// Between two cameras.
pub const GAP: u32 = 4;
pub const STRIP_BACKGROUND: Rgb<u8> = Rgb([24, 24, 24]);
const LINE: u32 = 16;
const STRIP_LINES: u32 = 4;
/// The strip under the frames: four lines of text.
pub const STRIP: u32 = STRIP_LINES * LINE + 6;
/// Tint strength for a patch reused once, and for one reused this many steps or more.
const TINT_ONCE: f32 = 0.4;
const TINT_FULL: f32 = 0.85;
const TINT_AGE: u32 = 8;
/// The tint lies in diagonal stripes, `STRIPE` overlay pixels apart and half as wide, so
/// the patch's own colours (a lamp lighting) still show between them.
const STRIPE: u32 = 6;

const TEXT: RGBColor = RGBColor(235, 235, 235);
const WARN: RGBColor = RGBColor(255, 110, 100);
const CALM: RGBColor = RGBColor(140, 220, 140);

/// One step, as an overlay draws it.
pub struct OverlayStep<'a> {
    /// The frames the towers saw, one per camera (all the same size).
    pub frames: &'a [RgbImage],
    pub patch_size: u32,
    pub report: &'a StepReport,
    /// The previous step's margin: what the `previous` gate compared with θ_m at this step
    /// (None on an episode's first step).
    pub gating_margin: Option<f32>,
}

/// The overlay of `step`, each frame pixel a `scale` x `scale` block.
pub fn render(step: &OverlayStep, scale: u32) -> Result<RgbImage> {
    let first = step
        .frames
        .first()
        .ok_or_else(|| anyhow!("no frame to overlay"))?;
    let (fw, fh) = first.dimensions();
    ensure!(scale >= 1, "the overlay's scale must be 1 or more");
    ensure!(
        step.patch_size > 0 && fw % step.patch_size == 0 && fh % step.patch_size == 0,
        "frames of {fw}x{fh} are not a whole grid of {}-pixel patches",
        step.patch_size
    );
    ensure!(
        step.frames.iter().all(|f| f.dimensions() == (fw, fh)),
        "the frames differ in size"
    );
    let n = step.frames.len() as u32;
    let width = n * fw * scale + (n - 1) * GAP;
    let mut out = RgbImage::from_pixel(width, fh * scale + STRIP, STRIP_BACKGROUND);
    let grid = Grid {
        patch: step.patch_size,
        across: fw / step.patch_size,
        per_image: (fw / step.patch_size) * (fh / step.patch_size),
        scale,
    };
    for (i, frame) in step.frames.iter().enumerate() {
        let x0 = i as u32 * (fw * scale + GAP);
        blit_scaled(&mut out, frame, x0, scale);
        let range = i * grid.per_image as usize..(i + 1) * grid.per_image as usize;
        let ages = step.report.reused_patch_ages.iter().copied();
        for (&id, age) in step
            .report
            .reused_patch_ids
            .iter()
            .zip(ages.chain(std::iter::repeat(1)))
        {
            if range.contains(&id) {
                tint(&mut out, grid.rect(id - range.start, x0), age);
            }
        }
        for &id in step
            .report
            .task_relevant_patch_ids
            .iter()
            .filter(|i| range.contains(i))
        {
            outline(&mut out, grid.rect(id - range.start, x0), scale.clamp(1, 3));
        }
    }
    draw_lines(&mut out, (6, fh * scale + 4), &strip_lines(step))?;
    Ok(out)
}

/// The patch grid of one frame, in the overlay's pixels.
struct Grid {
    patch: u32,
    across: u32,
    per_image: u32,
    scale: u32,
}

impl Grid {
    /// Patch `id`'s square (x, y, side) in the frame drawn at `x0`.
    fn rect(&self, id: usize, x0: u32) -> (u32, u32, u32) {
        let (row, col) = (id as u32 / self.across, id as u32 % self.across);
        let side = self.patch * self.scale;
        (x0 + col * side, row * side, side)
    }
}

/// The top-left pixel of patch `id` of camera `image` in an overlay of frames `frame_width`
/// wide: where its outline starts. `tint_probe` is a pixel of its tint.
pub fn patch_origin(
    image: u32,
    id: u32,
    frame_width: u32,
    patch_size: u32,
    scale: u32,
) -> (u32, u32) {
    let across = frame_width / patch_size;
    let side = patch_size * scale;
    let x0 = image * (frame_width * scale + GAP);
    (x0 + (id % across) * side, (id / across) * side)
}

pub fn tint_probe(
    image: u32,
    id: u32,
    frame_width: u32,
    patch_size: u32,
    scale: u32,
) -> (u32, u32) {
    let (x, y) = patch_origin(image, id, frame_width, patch_size, scale);
    // Near the middle, on a stripe: (k + k) % STRIPE is 0.
    let k = (patch_size * scale / 2) / STRIPE * STRIPE;
    (x + k, y + k)
}

fn blit_scaled(out: &mut RgbImage, frame: &RgbImage, x0: u32, scale: u32) {
    for (x, y, &p) in frame.enumerate_pixels() {
        for dy in 0..scale {
            for dx in 0..scale {
                out.put_pixel(x0 + x * scale + dx, y * scale + dy, p);
            }
        }
    }
}

/// How strongly a patch reused `age` steps in a row is tinted.
pub fn tint_strength(age: u32) -> f32 {
    let k = (age.clamp(1, TINT_AGE) - 1) as f32 / (TINT_AGE - 1) as f32;
    TINT_ONCE + (TINT_FULL - TINT_ONCE) * k
}

fn tint(out: &mut RgbImage, (x, y, side): (u32, u32, u32), age: u32) {
    let a = tint_strength(age);
    for py in y..y + side {
        for px in x..x + side {
            if ((px - x) + (py - y)) % STRIPE >= STRIPE / 2 {
                continue;
            }
            let p = out.get_pixel_mut(px, py);
            for c in 0..3 {
                p.0[c] = (f32::from(p.0[c]) * (1.0 - a) + f32::from(TINT.0[c]) * a).round() as u8;
            }
        }
    }
}

fn outline(out: &mut RgbImage, (x, y, side): (u32, u32, u32), width: u32) {
    let width = width.min(side / 2).max(1);
    for py in y..y + side {
        for px in x..x + side {
            let edge = px < x + width || px >= x + side - width;
            if edge || py < y + width || py >= y + side - width {
                out.put_pixel(px, py, OUTLINE);
            }
        }
    }
}

/// The strip's four lines: where the step is, its margin against θ_m, the gate's decision,
/// and what the cache held.
fn strip_lines(step: &OverlayStep) -> Vec<(String, RGBColor)> {
    let r = step.report;
    let cache = r.cache_state.as_str();
    let head = format!(
        "episode {} step {} | {} | cache: {cache}",
        r.episode,
        r.step,
        r.mode.as_str()
    );
    vec![
        (head, TEXT),
        margin_line(r),
        gate_line(step),
        (
            format!(
                "{} reused (tint: 1 to {TINT_AGE}+ steps in a row), {} task-relevant (outlined)",
                r.reused_patch_ids.len(),
                r.task_relevant_patch_ids.len()
            ),
            TEXT,
        ),
    ]
}

fn margin_line(r: &StepReport) -> (String, RGBColor) {
    let (m, t) = (r.margin, r.margin_threshold);
    match r.mode {
        CacheMode::Full | CacheMode::VlaCache => (format!("margin {m:.3}"), TEXT),
        CacheMode::Gated if m < t => (
            format!("margin {m:.3} < θ_m {t:.3}: the next step's gate fires"),
            WARN,
        ),
        CacheMode::Gated => (format!("margin {m:.3} >= θ_m {t:.3}"), CALM),
    }
}

fn gate_line(step: &OverlayStep) -> (String, RGBColor) {
    let r = step.report;
    let t = r.margin_threshold;
    let before = step.report.step.saturating_sub(1);
    if r.recomputed {
        return (
            "verify: own cached margin < θ_m, ran again in full".into(),
            WARN,
        );
    }
    match (r.gate_fired, step.gating_margin, r.scene_signal) {
        (true, Some(g), _) if g < t => (
            format!("gate fired: step {before}'s margin {g:.3} < θ_m {t:.3}, ran in full"),
            WARN,
        ),
        (true, _, Some(s)) => (format!("scene gate fired: drift {s:.4}, ran in full"), WARN),
        (true, _, None) => ("gate fired: ran in full".into(), WARN),
        (false, _, _) if r.mode == CacheMode::Full => {
            ("full inference: no cache, no gate".into(), TEXT)
        }
        (false, _, _) if r.mode == CacheMode::VlaCache => (
            "no gate (vla_cache): the cache is used whatever the margin".into(),
            TEXT,
        ),
        (false, Some(g), _) if r.cache_state == CacheState::Reused => (
            format!("gate open: step {before}'s margin {g:.3} >= θ_m, cache used"),
            CALM,
        ),
        (false, _, _) => (
            format!("gate: nothing to reuse ({})", r.cache_state.as_str()),
            TEXT,
        ),
    }
}

/// Draws `lines` (text, colour) one under the other from `(x, y)`, in the plots' font.
pub(crate) fn draw_lines(
    out: &mut RgbImage,
    (x, y): (u32, u32),
    lines: &[(String, RGBColor)],
) -> Result<()> {
    register_font();
    let (w, h) = out.dimensions();
    let root = BitMapBackend::with_buffer(out.as_mut(), (w, h)).into_drawing_area();
    for (k, (text, color)) in lines.iter().enumerate() {
        let style = (SANS, 13).into_font().color(color);
        let at = (x as i32, (y + k as u32 * LINE) as i32);
        root.draw_text(text, &style, at)
            .map_err(|e| anyhow!("overlay text: {e}"))?;
    }
    root.present().map_err(|e| anyhow!("overlay text: {e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A mid-grey frame with a little texture: no pixel is the tint or the outline.
    fn frame(size: u32) -> RgbImage {
        RgbImage::from_fn(size, size, |x, y| {
            Rgb([100 + (x % 7) as u8, 110, 90 + (y % 5) as u8])
        })
    }

    fn report() -> StepReport {
        StepReport {
            step: 3,
            mode: CacheMode::Gated,
            margin: 0.8,
            margin_threshold: 0.85,
            cache_state: CacheState::Reused,
            reused_patch_ids: vec![0, 5, 9, 15, 17, 30],
            reused_patch_ages: vec![1, 2, 8, 3, 1, 20],
            task_relevant_patch_ids: vec![1, 6, 16, 31],
            ..StepReport::default()
        }
    }

    /// Which patches of camera `image` are tinted (a tint pixel changed) and outlined (the
    /// corner is the outline's colour).
    fn marked(
        out: &RgbImage,
        frames: &[RgbImage],
        image: u32,
        scale: u32,
    ) -> (Vec<usize>, Vec<usize>) {
        let (fw, patch) = (frames[0].width(), 14);
        let n = (fw / patch) * (fw / patch);
        let (mut tinted, mut outlined) = (Vec::new(), Vec::new());
        for id in 0..n {
            let (cx, cy) = tint_probe(image, id, fw, patch, scale);
            let fx = cx - image * (fw * scale + GAP);
            let original = *frames[image as usize].get_pixel(fx / scale, cy / scale);
            if *out.get_pixel(cx, cy) != original {
                tinted.push((image * n + id) as usize);
            }
            let (ox, oy) = patch_origin(image, id, fw, patch, scale);
            if *out.get_pixel(ox, oy) == OUTLINE {
                outlined.push((image * n + id) as usize);
            }
        }
        (tinted, outlined)
    }

    #[test]
    fn reused_patches_are_tinted_and_task_relevant_ones_outlined() {
        let frames = vec![frame(56)];
        let r = report();
        let step = OverlayStep {
            frames: &frames,
            patch_size: 14,
            report: &r,
            gating_margin: Some(0.9),
        };
        let out = render(&step, 2).unwrap();
        assert_eq!(out.dimensions(), (112, 112 + STRIP));
        let (tinted, outlined) = marked(&out, &frames, 0, 2);
        // 16 patches a frame: ids past it are not this camera's.
        assert_eq!(tinted, vec![0, 5, 9, 15]);
        assert_eq!(outlined, vec![1, 6]);
        // Older reuse, deeper tint.
        let depth = |id: u32| {
            let (x, y) = tint_probe(0, id, 56, 14, 2);
            out.get_pixel(x, y).0[0]
        };
        assert!(depth(9) > depth(5) && depth(5) > depth(0));
        // The strip has text on it.
        let strip: std::collections::BTreeSet<[u8; 3]> = (112..112 + STRIP)
            .flat_map(|y| (0..112).map(move |x| (x, y)))
            .map(|(x, y)| out.get_pixel(x, y).0)
            .collect();
        assert!(strip.len() > 3, "{} colours in the strip", strip.len());
    }

    #[test]
    fn two_cameras_sit_side_by_side_with_their_own_patches() {
        let frames = vec![frame(56), frame(56)];
        let r = report();
        let step = OverlayStep {
            frames: &frames,
            patch_size: 14,
            report: &r,
            gating_margin: None,
        };
        let out = render(&step, 1).unwrap();
        assert_eq!(out.dimensions(), (2 * 56 + GAP, 56 + STRIP));
        assert_eq!(marked(&out, &frames, 0, 1), (vec![0, 5, 9, 15], vec![1, 6]));
        assert_eq!(marked(&out, &frames, 1, 1), (vec![17, 30], vec![16, 31]));
    }

    #[test]
    fn a_frame_off_the_patch_grid_is_refused() {
        let frames = vec![frame(50)];
        let r = report();
        let step = OverlayStep {
            frames: &frames,
            patch_size: 14,
            report: &r,
            gating_margin: None,
        };
        assert!(render(&step, 2).is_err());
    }
}
