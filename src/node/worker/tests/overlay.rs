//! `~/cache_overlay` from the worker's side: frames kept only while someone views it, and
//! what is handed over draws the step it came with.

use super::*;
use crate::node::overlay::draw;
use crate::plots::overlay::{tint_probe, STRIP, TINT};

/// Distance from `TINT`, summed over the channels.
fn off_tint(p: image::Rgb<u8>) -> i32 {
    (0..3)
        .map(|c| (i32::from(p.0[c]) - i32::from(TINT.0[c])).abs())
        .sum()
}

#[test]
fn overlays_are_made_only_for_a_viewer_and_draw_their_step() {
    let (mut w, shared, out) = worker(enabled());
    shared.offer_instruction("pick up the red block".into());
    shared.offer_frame(frame(now_ns(), "rgb8", 0));
    handle_pending(&mut w);
    assert!(
        out.overlays.lock().unwrap().is_empty(),
        "no viewer, no overlay"
    );
    assert_eq!(shared.counters().overlays_published, 0);

    shared.overlay_wanted.store(true, Ordering::Relaxed);
    let stamp = now_ns();
    // The same frame again: a static scene, so the cache reuses patches.
    shared.offer_frame(frame(stamp, "rgb8", 0));
    handle_pending(&mut w);
    assert_eq!(shared.counters().overlays_published, 1);
    let overlays = out.overlays.lock().unwrap();
    let overlay = &overlays[0];
    let diagnostics = out.diagnostics.lock().unwrap();
    let step = diagnostics.last().unwrap();
    assert_eq!(overlay.header.stamp, Time::from_nanos(stamp));
    assert_eq!(
        (overlay.report.episode, overlay.report.step),
        (step.episode, step.step)
    );
    assert_eq!(
        overlay.report.reused_patch_ids.len(),
        step.reused_patches as usize
    );
    assert!(
        !overlay.report.reused_patch_ids.is_empty(),
        "a static frame reuses"
    );
    assert_eq!(overlay.gating_margin, Some(diagnostics[0].margin));

    // The frame as the tower saw it (resized to its input), drawn at the scale set.
    let prepared = &overlay.frames.images[0];
    let (side, patch) = (prepared.width(), overlay.frames.patch_size);
    assert_eq!(side, 224, "the embedded policy's towers take 224 x 224");
    let msg = draw(overlay).unwrap();
    let scale = overlay.scale;
    assert_eq!(
        (msg.width, msg.height),
        (side * scale, side * scale + STRIP)
    );
    assert_eq!(msg.encoding, "rgb8");
    let drawn = image::RgbImage::from_raw(msg.width, msg.height, msg.data).unwrap();
    let patches = (side / patch) * (side / patch);
    for id in 0..patches {
        let (x, y) = tint_probe(0, id, side, patch, scale);
        let source = *prepared.get_pixel(x / scale, y / scale);
        let tinted = off_tint(*drawn.get_pixel(x, y)) < off_tint(source);
        let reused = overlay.report.reused_patch_ids.contains(&(id as usize));
        assert_eq!(tinted, reused, "patch {id}");
    }
}
