//! Our resize (fast_image_resize, Catmull-Rom) against PIL's BICUBIC on a committed image.

use std::path::Path;

use gated_vla::preprocess::prepare_frame;

#[test]
fn resize_stays_within_one_level_of_pil_bicubic_almost_everywhere() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/resize");
    let source = image::open(dir.join("source.png")).unwrap().to_rgb8();
    let pil = image::open(dir.join("pil_bicubic_224.png"))
        .unwrap()
        .to_rgb8();
    let ours = prepare_frame(&source, 224, false).unwrap();
    let diffs: Vec<i32> = ours
        .as_raw()
        .iter()
        .zip(pil.as_raw())
        .map(|(&a, &b)| (a as i32 - b as i32).abs())
        .collect();
    let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
    let max = *diffs.iter().max().unwrap();
    let exact = diffs.iter().filter(|&&d| d == 0).count() as f64 / diffs.len() as f64;
    let within_one = diffs.iter().filter(|&&d| d <= 1).count() as f64 / diffs.len() as f64;
    eprintln!(
        "vs PIL bicubic: mean |diff| {mean:.3}, max {max}, identical {:.1}%, within 1 level {:.2}%",
        100.0 * exact,
        100.0 * within_one
    );
    assert!(mean < 0.5, "mean abs difference {mean}");
    assert!(
        within_one > 0.99,
        "only {within_one} of the values within one level"
    );
}

#[test]
fn center_crop_keeps_the_center() {
    // A frame whose border (outside the 0.9-area crop) is black and center white.
    let frame = image::RgbImage::from_fn(300, 300, |x, y| {
        let inside = (4..296).contains(&x) && (4..296).contains(&y);
        image::Rgb(if inside { [255; 3] } else { [0; 3] })
    });
    let cropped = prepare_frame(&frame, 224, true).unwrap();
    assert_eq!(cropped.dimensions(), (224, 224));
    assert!(
        cropped.pixels().all(|p| p.0 == [255; 3]),
        "the crop must leave the border out"
    );
    let plain = prepare_frame(&frame, 224, false).unwrap();
    assert!(plain.get_pixel(0, 0).0[0] < 10);
}
