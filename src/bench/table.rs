//! `gvla bench`'s table, as Markdown.

use super::BenchReport;

/// The table as markdown.
pub fn markdown(report: &BenchReport) -> String {
    let weights = match report.quantization {
        Some(q) => format!("{} (LLM linear layers {q})", report.dtype),
        None => report.dtype.clone(),
    };
    let machine = match &report.rates {
        Some(rates) => format!("{} threads on {}", report.threads, rates.cpu),
        None => report.device.clone(),
    };
    let mut s = format!(
        "checkpoint `{}` (weights {}), {} x {}, {} frames, mean static share {:.2}, θ_m {}, peak RSS {:.0} MB for {} engine(s) of {:.0} MB of weights ({:.2}x)\n\n",
        report.checkpoint, report.weights, weights, machine, report.frames,
        report.mean_static_share, report.margin_threshold, report.peak_rss_mb, report.engines,
        report.weights_mb, report.peak_rss_mb / (report.weights_mb * report.engines as f64)
    );
    s.push_str("| mode | median step ms | vision ms | prefill ms | decode ms | selection ms (share) | TFLOPs (paper) | TFLOPs (complete) | gate rate | reused patches | agreement | step time / full | prefill time / full | TFLOPs / full | complete / full |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for m in &report.modes {
        s.push_str(&format!(
            "| {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} ({:.2}%) | {:.4} | {:.4} | {:.2} | {:.1} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            m.mode.as_str(), m.median_step_ms, m.median_vision_ms, m.median_prefill_ms, m.median_decode_ms,
            m.median_selection_ms, 100.0 * m.selection_share,
            m.tflops, m.tflops_complete, m.gate_rate, m.mean_reused_patches, m.token_agreement_with_full,
            m.step_time_ratio, m.prefill_time_ratio, m.tflops_ratio, m.tflops_complete_ratio
        ));
    }
    if let Some(m) = &report.float_full {
        s.push_str(&format!(
            "| full, float weights | {:.1} | {:.1} | {:.1} | {:.1} | | {:.4} | {:.4} | | | | **quantized / float: {:.3}** | {:.3} | | |\n",
            m.median_step_ms, m.median_vision_ms, m.median_prefill_ms, m.median_decode_ms,
            m.tflops, m.tflops_complete, 1.0 / m.step_time_ratio, 1.0 / m.prefill_time_ratio
        ));
    }
    if let Some(p) = &report.peer {
        s.push_str(&format!(
            "| PyTorch {} eager ({} threads) | {:.1} | {:.1} | {:.1} | {:.1} | | | | | | | **full / PyTorch: {:.3}** | | | |\n",
            p.torch, p.threads, p.median_step_ms, p.median_vision_ms, p.median_prefill_ms,
            p.median_decode_ms, p.step_time_ratio
        ));
    }
    let float: Vec<String> = report
        .modes
        .iter()
        .filter_map(|m| {
            m.token_agreement_with_float
                .zip(m.tokens_equal_to_float)
                .map(|(a, t)| format!("{} {a:.3} of frames ({t:.3} of tokens)", m.mode.as_str()))
        })
        .collect();
    if !float.is_empty() {
        s.push_str(&format!(
            "\ntoken agreement with float full on the same frames: {}\n",
            float.join(", ")
        ));
    }
    if let Some(rates) = &report.rates {
        s.push_str(&format!(
            "\nmachine (same run): GEMM {:.1} GFLOP/s at the prefill's shapes, memory read {:.1} GB/s\n",
            rates.gemm_gflops, rates.memory_gbs
        ));
    }
    if let Some(b) = &report.bounds {
        s.push_str(&format!(
            "full prefill: {:.1} GFLOP over {} rows at {:.1} GFLOP/s = {:.0}% of the GEMM rate; decode: {:.1} ms a token, bound {:.1} ms ({:.0} MB of weights at the measured bandwidth) = {:.2}x the bound\n",
            b.prefill_gflop, b.prefill_rows, b.prefill_gflops, 100.0 * b.prefill_share_of_gemm,
            b.decode_ms_per_token, b.decode_bound_ms, b.decode_weight_mb,
            b.decode_ms_per_token / b.decode_bound_ms
        ));
    }
    if let Some(mem) = &report.memory {
        s.push_str(&format!(
            "\nmemory over {} steps: RSS {:.1} MB after 10%, {:.1} MB at the end; K/V store {:.2} MB\n",
            mem.steps, mem.rss_mb_after_10_percent, mem.rss_mb_at_end, mem.kv_store_mb
        ));
    }
    s
}
