//! The gated VLA-Cache engine on the golden fixtures: exact where it must be exact, and it
//! saves the compute its schedule says.

mod common;

use common::*;
use gated_vla::policy::static_patches::static_patches;
use gated_vla::policy::{CacheConfig, CacheMode, CacheState, GateMode, StepReport, ThresholdMode};
use image::RgbImage;

const VARIANT: &str = "tiny-sharded";

fn run(cache: CacheConfig, frames: &[RgbImage], instruction: &str) -> Vec<StepReport> {
    let mut engine = engine(VARIANT, cache);
    frames
        .iter()
        .map(|f| engine.step(f, instruction).unwrap())
        .collect()
}

fn tokens(reports: &[StepReport]) -> Vec<Vec<u32>> {
    reports.iter().map(|r| r.token_ids.clone()).collect()
}

#[test]
fn repeated_frame_reuses_patches_and_decodes_the_full_tokens() {
    let reference = reference(VARIANT);
    let all = frames(&reference);
    // Frame 3 repeats frame 2; the first step of the episode is a full (cold) one.
    let episode = [all[2].clone(), all[3].clone()];
    let cached = run(mode(CacheMode::VlaCache), &episode, &reference.instruction);
    assert_eq!(cached[0].cache_state, CacheState::Cold);
    assert_eq!(cached[1].cache_state, CacheState::Reused);
    assert!(
        cached[1].reused_patches > 0,
        "a repeated frame must reuse patches"
    );
    assert!(cached[1].tflops < cached[1].tflops_full);
    assert_eq!(cached[1].token_ids, reference.steps[3].token_ids);
    assert!((cached[1].margin - reference.steps[3].margin).abs() < 1e-3);
}

#[test]
fn gate_at_one_is_full_inference_and_gate_at_zero_is_vla_cache() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let full = run(mode(CacheMode::Full), &frames, &reference.instruction);
    let vla_cache = run(mode(CacheMode::VlaCache), &frames, &reference.instruction);
    let always = CacheConfig {
        margin_threshold: 1.0,
        ..mode(CacheMode::Gated)
    };
    let never = CacheConfig {
        margin_threshold: 0.0,
        ..mode(CacheMode::Gated)
    };
    let gated_always = run(always, &frames, &reference.instruction);
    let gated_never = run(never, &frames, &reference.instruction);
    assert_eq!(tokens(&gated_always), tokens(&full));
    assert!(gated_always[1..]
        .iter()
        .all(|r| r.gate_fired && r.cache_state == CacheState::Invalidated));
    assert!(gated_always
        .iter()
        .all(|r| r.reused_patches == 0 && r.tflops == r.tflops_full));
    assert_eq!(tokens(&gated_never), tokens(&vla_cache));
    assert!(gated_never.iter().all(|r| !r.gate_fired));
    for (a, b) in gated_never.iter().zip(&vla_cache) {
        assert_eq!(a.reused_patch_ids, b.reused_patch_ids);
        assert_eq!(a.tflops, b.tflops);
    }
    // The moving object makes blind caching drift on this model: the comparison has teeth.
    assert_ne!(tokens(&vla_cache), tokens(&full));
}

/// θ_m between two steps' margins: the step after the low margin runs full, the step after
/// the high one reuses. The gate reads the previous step's margin, never the current one's.
#[test]
fn the_gate_reads_the_previous_steps_margin() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let vla_cache = run(mode(CacheMode::VlaCache), &frames, &reference.instruction);
    let mut margins: Vec<f32> = vla_cache.iter().map(|r| r.margin).collect();
    margins.sort_by(f32::total_cmp);
    margins.dedup();
    assert!(
        margins.len() >= 2,
        "the fixture's steps need different margins"
    );
    let mut fired_after_low = false;
    let mut reused_after_high = false;
    for pair in margins.windows(2) {
        let threshold = (pair[0] + pair[1]) / 2.0;
        let gated = CacheConfig {
            margin_threshold: threshold,
            ..mode(CacheMode::Gated)
        };
        let steps = run(gated, &frames, &reference.instruction);
        assert_eq!(steps[0].cache_state, CacheState::Cold);
        for (before, step) in steps.iter().zip(&steps[1..]) {
            assert_eq!(
                step.gate_fired,
                before.margin < threshold,
                "θ_m {threshold}: previous margin {}, this margin {}",
                before.margin,
                step.margin
            );
            if step.gate_fired {
                assert_eq!(step.cache_state, CacheState::Invalidated);
                assert_eq!(step.reused_patches, 0);
                assert_eq!(step.tflops, step.tflops_full);
                fired_after_low = true;
            } else {
                assert_eq!(step.cache_state, CacheState::Reused);
                reused_after_high |= step.reused_patches > 0;
            }
        }
    }
    assert!(
        fired_after_low && reused_after_high,
        "both outcomes must occur"
    );
}

#[test]
fn only_static_task_irrelevant_patches_are_reused() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let cache = mode(CacheMode::VlaCache);
    let reports = run(cache.clone(), &frames, &reference.instruction);
    let mut reused_any = false;
    for (i, report) in reports.iter().enumerate().skip(1) {
        let statics: Vec<usize> = static_patches(
            &frames[i - 1],
            &frames[i],
            14,
            cache.similarity_threshold,
            cache.max_reused_patches,
        )
        .iter()
        .map(|p| p.index)
        .collect();
        assert_eq!(report.static_patches, statics.len());
        assert!(
            report.reused_patch_ids.iter().all(|p| statics.contains(p)),
            "frame {i}"
        );
        reused_any |= report.reused_patches > 0;
    }
    assert!(reused_any);
}

#[test]
fn changed_instruction_starts_a_cold_episode() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let mut engine = engine(VARIANT, mode(CacheMode::VlaCache));
    let first = engine.step(&frames[0], &reference.instruction).unwrap();
    let second = engine.step(&frames[1], &reference.instruction).unwrap();
    let other = engine
        .step(&frames[2], "push the blue block to the left")
        .unwrap();
    assert_eq!(
        (first.episode, first.step, first.cache_state),
        (0, 0, CacheState::Cold)
    );
    assert_eq!(
        (second.episode, second.step, second.cache_state),
        (0, 1, CacheState::Reused)
    );
    assert_eq!(
        (other.episode, other.step, other.cache_state),
        (1, 0, CacheState::Cold)
    );
    assert_eq!(other.reused_patches, 0);
    engine.reset();
    let after_reset = engine
        .step(&frames[3], "push the blue block to the left")
        .unwrap();
    assert_eq!(
        (
            after_reset.episode,
            after_reset.step,
            after_reset.cache_state
        ),
        (2, 0, CacheState::Cold)
    );
}

#[test]
fn no_reusable_patch_reuses_nothing_and_matches_full() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    // Every patch changes: an inverted frame shares no static patch with the original.
    let mut inverted = frames[0].clone();
    image::imageops::invert(&mut inverted);
    let episode = [frames[0].clone(), inverted];
    let cached = run(mode(CacheMode::VlaCache), &episode, &reference.instruction);
    let full = run(mode(CacheMode::Full), &episode, &reference.instruction);
    assert_eq!(cached[1].static_patches, 0);
    assert_eq!(cached[1].reused_patches, 0);
    assert_eq!(cached[1].tflops, cached[1].tflops_full);
    assert_eq!(tokens(&cached), tokens(&full));
    // Static patches exist, but all are task-relevant: nothing is reusable either.
    let all_relevant = CacheConfig {
        task_relevant_patches: 256,
        ..mode(CacheMode::VlaCache)
    };
    let repeated = [frames[2].clone(), frames[3].clone()];
    let cached = run(all_relevant, &repeated, &reference.instruction);
    assert!(cached[1].static_patches > 0);
    assert_eq!(cached[1].reused_patches, 0);
}

#[test]
fn reused_step_saves_the_flops_its_schedule_says() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let reports = run(
        mode(CacheMode::VlaCache),
        &frames[..3],
        &reference.instruction,
    );
    let (d, m) = (64.0, 128.0);
    let layer = |n: f64| 4.0 * n * d * d + 2.0 * n * n * d + 3.0 * n * d * m;
    for report in &reports[1..] {
        assert!(report.reused_patches > 0);
        let prompt_len = reference.input_ids.len() + 256;
        let expected_saving: f64 = report
            .layer_reuse
            .iter()
            .map(|share| {
                let dropped = (share * 256.0).round() as f64;
                layer(prompt_len as f64) - layer(prompt_len as f64 - dropped)
            })
            .sum::<f64>()
            / 1e12;
        let saving = report.tflops_full - report.tflops;
        assert!(
            (saving - expected_saving).abs() < 1e-12,
            "saved {saving}, schedule says {expected_saving}"
        );
        // The dropped set only grows with depth, and layer 0 computes everything.
        assert_eq!(report.layer_reuse[0], 0.0);
        assert!(report.layer_reuse.windows(2).all(|w| w[1] >= w[0]));
        assert!(report.tflops_complete < report.tflops_complete_full);
    }
}

/// A long synthetic episode at the fixture's shape (a scene that moves and holds still).
fn synthetic_frames(n: usize) -> Vec<RgbImage> {
    let episode = gated_vla::synthetic::SyntheticEpisode::new(96, 96, n, 3);
    (0..n).map(|t| episode.frame(t)).collect()
}

#[test]
fn verify_publishes_no_cached_step_below_theta_and_recomputes_as_full_does() {
    let reference = reference(VARIANT);
    let frames = synthetic_frames(24);
    let full = run(mode(CacheMode::Full), &frames, &reference.instruction);
    // θ_m between the margins this model gives, so that some cached steps fall below it.
    let mut margins: Vec<f32> = full.iter().map(|r| r.margin).collect();
    margins.sort_by(f32::total_cmp);
    let mut recomputed = 0;
    for theta in margins.windows(2).map(|w| (w[0] + w[1]) / 2.0) {
        let verify = CacheConfig {
            margin_threshold: theta,
            gate_mode: GateMode::Verify,
            ..mode(CacheMode::Gated)
        };
        for (step, f) in run(verify, &frames, &reference.instruction)
            .iter()
            .zip(&full)
        {
            assert_eq!(step.margin_threshold, theta);
            if step.recomputed {
                recomputed += 1;
                // The full pass on the same frame: its tokens and margin, and it cost more
                // than full inference alone.
                assert_eq!(step.token_ids, f.token_ids, "step {}", step.step);
                assert!((step.margin - f.margin).abs() < 1e-5);
                assert_eq!(step.cache_state, CacheState::Invalidated);
                assert!(step.tflops > step.tflops_full);
                assert!(step.tflops_complete > step.tflops_complete_full);
            }
            // Whatever is published below θ_m was computed in full.
            if step.margin < theta {
                assert_ne!(step.cache_state, CacheState::Reused, "step {}", step.step);
            }
        }
    }
    assert!(recomputed > 0, "no θ_m of the grid made verify recompute");
}

#[test]
fn the_quantile_threshold_gates_its_target_share_of_a_long_episode() {
    let reference = reference(VARIANT);
    let frames = synthetic_frames(160);
    for rate in [0.2f32, 0.5] {
        let quantile = CacheConfig {
            margin_threshold_mode: ThresholdMode::Quantile,
            target_gate_rate: rate,
            margin_window: 40,
            margin_threshold_floor: 0.0,
            margin_threshold_ceiling: 1.0,
            ..mode(CacheMode::Gated)
        };
        let steps = run(quantile, &frames, &reference.instruction);
        // Past the warm-up, the gate fires on about the target share of steps.
        let judged = &steps[10..];
        let fired = judged.iter().filter(|s| s.gate_fired).count() as f32 / judged.len() as f32;
        assert!(
            (fired - rate).abs() < 0.1,
            "target {rate}: fired on {fired}"
        );
        let thetas: Vec<f32> = judged.iter().map(|s| s.margin_threshold).collect();
        assert!(
            thetas.iter().any(|&t| t != thetas[0]),
            "θ_m in force follows the margins"
        );
    }
}

/// Longest run of consecutive steps each patch was reused in.
fn longest_reuse_run(reports: &[StepReport]) -> usize {
    let mut runs = std::collections::HashMap::<usize, usize>::new();
    let mut longest = 0;
    for report in reports {
        runs = report
            .reused_patch_ids
            .iter()
            .map(|&p| (p, runs.get(&p).copied().unwrap_or(0) + 1))
            .collect();
        longest = longest.max(runs.values().copied().max().unwrap_or(0));
    }
    longest
}

#[test]
fn max_reuse_age_bounds_every_patchs_run_of_reuse() {
    let reference = reference(VARIANT);
    // One frame held still: every patch static at every step.
    let episode = vec![frames(&reference)[2].clone(); 8];
    let cache = |max_reuse_age| CacheConfig {
        max_reuse_age,
        task_relevant_patches: 0,
        ..mode(CacheMode::VlaCache)
    };
    let unbounded = run(cache(0), &episode, &reference.instruction);
    assert_eq!(longest_reuse_run(&unbounded), episode.len() - 1);
    for max_age in [1, 3] {
        let bounded = run(cache(max_age), &episode, &reference.instruction);
        assert_eq!(
            longest_reuse_run(&bounded),
            max_age,
            "max_reuse_age {max_age}"
        );
        // The diagnostics' histogram says the same: nothing reused past the bound, and it
        // counts every reused patch.
        let mut ages = vec![0u32; 8];
        for r in &bounded {
            let total: u32 = r.reused_age_histogram.iter().sum();
            assert_eq!(total as usize, r.reused_patches);
            for (a, &n) in ages.iter_mut().zip(&r.reused_age_histogram) {
                *a += n;
            }
        }
        assert!(
            ages[max_age - 1] > 0 && ages[max_age..].iter().all(|&n| n == 0),
            "{ages:?}"
        );
        assert!(bounded[1..]
            .iter()
            .all(|r| r.cache_state == CacheState::Reused));
    }
}

/// Twelve frames of the fixture's third, the top-left eighth of the frame (whole patches
/// after the resize) fading to white a little each step.
fn fading_episode(reference: &Reference) -> Vec<RgbImage> {
    let base = frames(reference)[2].clone();
    let (w, h) = base.dimensions();
    let fade = |t: u32| {
        let mut frame = base.clone();
        for (x, y, px) in frame.enumerate_pixels_mut() {
            if x < w / 4 && y < h / 4 {
                for c in px.0.iter_mut() {
                    *c = c.saturating_add((4 * t) as u8);
                }
            }
        }
        frame
    };
    (0..12).map(fade).collect()
}

/// A patch that fades a little each step: each step's change passes the static test, the
/// sum does not. Against the previous frame the patch is reused throughout; against the
/// frame its K/V came from it is computed again once the sum crosses the threshold, and again
/// each time the fade adds up anew.
#[test]
fn the_anchor_reference_recomputes_a_slow_fade_once_it_adds_up() {
    use gated_vla::policy::static_patches::patch_similarities;
    use gated_vla::policy::StaticReference;
    let reference = reference(VARIANT);
    let episode = fading_episode(&reference);
    let threshold = 0.999;
    let step_sims = patch_similarities(&episode[5], &episode[6], 8);
    let sum_sims = patch_similarities(&episode[0], &episode[11], 8);
    assert!(
        step_sims[0] >= threshold,
        "one step passes: {}",
        step_sims[0]
    );
    assert!(sum_sims[0] < threshold, "the sum does not: {}", sum_sims[0]);
    let cache = |static_reference| CacheConfig {
        static_reference,
        similarity_threshold: threshold,
        // Every patch that passes counts, the fading ones included.
        max_reused_patches: 4096,
        task_relevant_patches: 0,
        ..mode(CacheMode::VlaCache)
    };
    let previous = run(
        cache(StaticReference::Previous),
        &episode,
        &reference.instruction,
    );
    let anchor = run(
        cache(StaticReference::Anchor),
        &episode,
        &reference.instruction,
    );
    let statics = |reports: &[StepReport]| -> Vec<usize> {
        reports[1..].iter().map(|r| r.static_patches).collect()
    };
    let (p, a) = (statics(&previous), statics(&anchor));
    let all = p[0];
    assert!(
        p.iter().all(|&n| n == all),
        "previous: every patch static at every step {p:?}"
    );
    assert!(a.iter().all(|&n| n <= all));
    assert!(
        a.iter().any(|&n| n < all),
        "anchor: the fade is caught {a:?}"
    );
    // Every frame but the fade's region is the same: only fading patches are recomputed.
    assert!(a.iter().all(|&n| n + 16 >= all), "{a:?}");
}

/// The scene gate sees the fade the margin cannot: with θ_m at 0 (the margin gate never
/// fires), the drift of the patches to reuse from their anchors drops the cache.
#[test]
fn the_scene_gate_drops_the_cache_when_the_reused_patches_drift() {
    use gated_vla::policy::cache_config::SceneGate;
    let reference = reference(VARIANT);
    let episode = fading_episode(&reference);
    let cache = |scene_gate, scene_gate_threshold| CacheConfig {
        margin_threshold: 0.0,
        similarity_threshold: 0.999,
        max_reused_patches: 4096,
        task_relevant_patches: 0,
        scene_gate,
        scene_gate_threshold,
        ..mode(CacheMode::Gated)
    };
    let fired = |reports: &[StepReport]| reports.iter().filter(|r| r.gate_fired).count();
    let off = run(cache(SceneGate::Off, 0.0), &episode, &reference.instruction);
    assert_eq!(fired(&off), 0);
    assert!(off.iter().all(|r| r.scene_signal.is_none()));
    for gate in [SceneGate::MaxDrift, SceneGate::AttentionDrift] {
        let watched = run(cache(gate, 0.0), &episode, &reference.instruction);
        let signals: Vec<f32> = watched[1..]
            .iter()
            .map(|r| r.scene_signal.unwrap())
            .collect();
        assert!(signals.iter().any(|&s| s > 0.0), "{gate:?}: {signals:?}");
        let fired_steps = fired(&watched);
        assert!(fired_steps > 0, "{gate:?}");
        // At its top the gate never fires, and the run is the one without it.
        let calm = run(cache(gate, 1.0), &episode, &reference.instruction);
        assert_eq!(fired(&calm), 0, "{gate:?}");
        assert_eq!(tokens(&calm), tokens(&off));
    }
}

/// The overlay of a real step: on the frame as the engine prepared it, the reused patches
/// (the step's `reused_patch_ids`) tinted and exactly the task-relevant ones outlined; the
/// ids and ages the overlay reads stay out of replay's steps.jsonl.
#[test]
fn the_overlay_marks_the_steps_reused_and_task_relevant_patches() {
    use gated_vla::plots::overlay::{render, OverlayStep};
    use gated_vla::policy::step_report::reuse_age_histogram;
    use gated_vla::preprocess::prepare_frame;
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let mut engine = engine(VARIANT, mode(CacheMode::VlaCache));
    assert!(engine.prepared_frames().is_none());
    let mut marked = 0;
    for frame in &frames {
        let report = engine.step(frame, &reference.instruction).unwrap();
        let seen = engine.prepared_frames().unwrap().to_vec();
        let expected = prepare_frame(frame, 224, engine.preprocessing()).unwrap();
        assert_eq!(seen, vec![expected], "step {}", report.step);
        assert_eq!(
            report.task_relevant_patch_ids.len(),
            report.task_relevant_patches
        );
        assert_eq!(
            report.reused_patch_ages.len(),
            report.reused_patch_ids.len()
        );
        assert_eq!(
            reuse_age_histogram(&report.reused_patch_ages),
            report.reused_age_histogram
        );
        let step = OverlayStep {
            frames: &seen,
            patch_size: 14,
            report: &report,
            gating_margin: None,
        };
        let overlay = render(&step, 2).unwrap();
        let (tinted, outlined) = overlay_marks(&overlay, &seen, 14, 2);
        let mut relevant = report.task_relevant_patch_ids.clone();
        relevant.sort_unstable();
        assert_eq!(tinted, report.reused_patch_ids, "step {}", report.step);
        assert_eq!(outlined, relevant, "step {}", report.step);
        marked += usize::from(!tinted.is_empty() && !outlined.is_empty());
        let line = serde_json::to_string(&report).unwrap();
        assert!(!line.contains("task_relevant_patch_ids") && !line.contains("reused_patch_ages"));
    }
    assert!(
        marked > 0,
        "no step both reused and kept task-relevant patches"
    );
}

/// Full inference keeps no cache, but its prepared frames are still there to draw on.
#[test]
fn full_inference_keeps_the_frame_it_saw_for_an_overlay() {
    let reference = reference(VARIANT);
    let frames = frames(&reference);
    let mut engine = engine(VARIANT, mode(CacheMode::Full));
    let report = engine.step(&frames[1], &reference.instruction).unwrap();
    let seen = engine
        .prepared_frames()
        .expect("full mode's prepared frame");
    assert_eq!(seen.len(), 1);
    assert_eq!(seen[0].dimensions(), (224, 224));
    assert!(report.reused_patch_ids.is_empty() && report.task_relevant_patch_ids.is_empty());
}
