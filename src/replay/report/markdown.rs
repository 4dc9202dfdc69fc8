//! The replay report as Markdown (`report.md`).

use std::fmt::Write as _;

use super::Report;

/// Four significant digits, in scientific notation for small values (the demo's TFLOPs).
fn sig(x: f64) -> String {
    if x != 0.0 && x.abs() < 0.01 {
        format!("{x:.3e}")
    } else {
        format!("{x:.4}")
    }
}

fn opt_threshold(t: Option<f32>) -> String {
    t.map_or("-".to_string(), |t| format!("{t}"))
}

/// report.md: the same figures as report.json, for people.
pub fn markdown(report: &Report) -> String {
    let mut md = String::new();
    let w = &mut md;
    // Writing into a String cannot fail.
    let _ = writeln!(w, "# Replay report: {}\n", report.bag);
    status_and_inputs(w, report);
    episodes(w, report);
    if !report.runs.is_empty() {
        runs(w, report);
    }
    let _ = writeln!(
        w,
        "Per-step records: `steps.jsonl`. Latency and throughput vary from run to run and are kept out of this file: see `timing.json`."
    );
    md
}

/// Whether the replay completed, and what it read.
fn status_and_inputs(w: &mut String, report: &Report) {
    match (&report.fault, report.status) {
        (Some(f), status) => {
            let _ = writeln!(
                w,
                "**Status: {}.** The replay stopped at a fault ({}): {}\n\nThe figures below cover the {} frames replayed before it.\n",
                status.to_uppercase(),
                f.kind,
                f.message,
                report.frames_replayed
            );
        }
        (None, _) => {
            let _ = writeln!(w, "**Status: complete.**\n");
        }
    }
    let _ = writeln!(
        w,
        "- image topic: `{}` ({}); frames prepared by `{}`, center crop {}\n- instruction topic: `{}`\n- frames in the bag: {}; replayed: {}; without an instruction: {}; empty instructions refused: {}\n",
        report.image_topic.as_deref().unwrap_or("-"),
        report.image_type.as_deref().unwrap_or("-"),
        report.image_pipeline.as_str(),
        if report.center_crop { "on" } else { "off" },
        report.instruction_topic.as_deref().unwrap_or("(none: fixed --instruction)"),
        report.frames_in_bag,
        report.frames_replayed,
        report.frames_without_instruction,
        report.empty_instructions_refused,
    );
    if let Some(wrist) = &report.wrist_topic {
        let _ = writeln!(
            w,
            "- OpenVLA-OFT inputs: wrist camera `{wrist}`, proprio `{}`; frames left out for a missing or out-of-sync one: {}\n",
            report.proprio_topic.as_deref().unwrap_or("(not used)"),
            report.frames_incomplete,
        );
    }
    if report.frames_stale > 0 {
        let _ = writeln!(
            w,
            "- Frames past stale_image_timeout on arrival, left out as the node leaves them: {}\n",
            report.frames_stale
        );
    }
}

/// The episodes the instructions made.
fn episodes(w: &mut String, report: &Report) {
    if !report.episodes.is_empty() {
        let _ = writeln!(
            w,
            "## Episodes\n\n| episode | first frame | steps | instruction |\n|---:|---:|---:|---|"
        );
        for e in &report.episodes {
            let _ = writeln!(
                w,
                "| {} | {} | {} | {} |",
                e.index, e.first_frame, e.steps, e.instruction
            );
        }
        let _ = writeln!(w);
    }
}

/// Each run against full: compute, gating, agreement, action differences, the plots.
fn runs(w: &mut String, report: &Report) {
    let _ = writeln!(
        w,
        "## Runs\n\nAgreement: share of steps whose action tokens (OpenVLA-OFT: the whole chunk's) equal full inference's on the same frame. \
         TFLOPs per step: prefill is the VLA-Cache convention (LLM prefill only), complete counts everything a step runs.\n"
    );
    let _ = writeln!(
        w,
        "| run | θ_m | steps | episodes | gate rate | reuse rate | reused patches | TFLOPs prefill | / full | TFLOPs complete | / full | token agreement | margin mean | margin min | margin median | guard refused | clipped |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for r in &report.runs {
        let _ = writeln!(
            w,
            "| {} | {} | {} | {} | {:.1}% | {:.1}% | {:.1} | {} | {:.3} | {} | {:.3} | {:.1}% ({}/{}) | {:.4} | {:.4} | {:.4} | {} | {} |",
            r.name,
            opt_threshold(r.margin_threshold),
            r.steps,
            r.episodes,
            100.0 * r.gate_rate,
            100.0 * r.reuse_rate,
            r.mean_reused_patches,
            sig(r.tflops.mean),
            r.tflops.ratio_to_full,
            sig(r.tflops_complete.mean),
            r.tflops_complete.ratio_to_full,
            100.0 * r.token_agreement,
            r.steps_agreeing,
            r.steps,
            r.margin.mean,
            r.margin.min,
            r.margin.median,
            r.refused,
            r.clipped,
        );
    }
    let _ = writeln!(
        w,
        "\n## Mean absolute action difference from full\n\n| run | x | y | z | roll | pitch | yaw | gripper |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    );
    for r in &report.runs {
        let dims: Vec<String> = r.action_mad.iter().map(|d| format!("{d:.5}")).collect();
        let _ = writeln!(w, "| {} | {} |", r.name, dims.join(" | "));
    }
    let _ = writeln!(
        w,
        "\n## Plots\n\n![gating trace](gating_trace.png)\n\n![threshold sensitivity](threshold_sensitivity.png)\n\n![accuracy vs compute](accuracy_compute.png)\n"
    );
}
