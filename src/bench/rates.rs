//! What this machine can do, measured in the bench's own run: the GEMM rate at the prefill's
//! shapes and the memory bandwidth, the two bounds a step is judged against.

use std::time::Instant;

use candle_core::{Device, Result, Tensor};
use rayon::prelude::*;
use serde::Serialize;

use crate::model::config::TextConfig;

#[derive(Debug, Clone, Serialize)]
pub struct MachineRates {
    pub cpu: String,
    /// candle's GEMM at the prefill's shapes, weights pre-transposed as the model keeps them.
    pub gemm_gflops: f64,
    /// Reading a buffer far larger than the caches, on every thread.
    pub memory_gbs: f64,
}

/// The CPU model from /proc/cpuinfo.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// The (rows, in, out) products of one Llama layer over `rows` prompt rows.
pub fn prefill_shapes(text: &TextConfig, rows: usize) -> Vec<(usize, usize, usize)> {
    let (d, m) = (text.hidden_size, text.intermediate_size);
    let q = text.num_attention_heads * text.head_dim();
    let qkv = q + 2 * text.num_kv_heads() * text.head_dim();
    vec![(rows, d, qkv), (rows, q, d), (rows, d, 2 * m), (rows, m, d)]
}

/// Best of `reps` runs of the shapes' products, as one rate.
pub fn gemm_gflops(shapes: &[(usize, usize, usize)], reps: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let mut flops = 0.0;
    let mut seconds = 0.0;
    for &(rows, k, n) in shapes {
        let x = Tensor::randn(0f32, 1., (rows, k), &dev)?;
        let w = Tensor::randn(0f32, 1., (k, n), &dev)?;
        let mut best = f64::INFINITY;
        for _ in 0..reps {
            let start = Instant::now();
            std::hint::black_box(x.matmul(&w)?);
            best = best.min(start.elapsed().as_secs_f64());
        }
        flops += 2.0 * (rows * k * n) as f64;
        seconds += best;
    }
    Ok(flops / seconds / 1e9)
}

/// Read bandwidth over 512 MiB, best of five.
pub fn memory_gbs() -> f64 {
    let buffer = vec![1f32; 128 << 20];
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let start = Instant::now();
        let sum: f32 = buffer
            .par_chunks(1 << 16)
            .map(|c| {
                let mut acc = [0f32; 16];
                for block in c.chunks_exact(16) {
                    for (a, &v) in acc.iter_mut().zip(block) {
                        *a += v;
                    }
                }
                acc.iter().sum::<f32>()
            })
            .sum();
        std::hint::black_box(sum);
        best = best.min(start.elapsed().as_secs_f64());
    }
    (buffer.len() * 4) as f64 / best / 1e9
}

/// Weights of every LLM linear layer and lm_head: what one decode token reads.
pub fn decode_weights(text: &TextConfig) -> usize {
    let (d, m) = (text.hidden_size, text.intermediate_size);
    let q = text.num_attention_heads * text.head_dim();
    let kv = text.num_kv_heads() * text.head_dim();
    let layer = d * (q + 2 * kv) + q * d + 3 * d * m;
    text.num_hidden_layers * layer + d * text.vocab_size
}

/// Floating-point operations of a full prefill over `rows` (causal attention counted whole,
/// as it is computed) with lm_head on one row.
pub fn prefill_flops(text: &TextConfig, rows: usize) -> f64 {
    let q = text.num_attention_heads * text.head_dim();
    let linear: usize = prefill_shapes(text, rows)
        .iter()
        .map(|(r, k, n)| r * k * n)
        .sum();
    let attention = 2 * rows * rows * q;
    2.0 * (text.num_hidden_layers * (linear + attention) + text.hidden_size * text.vocab_size)
        as f64
}

pub fn measure(text: &TextConfig, prefill_rows: usize) -> Result<MachineRates> {
    Ok(MachineRates {
        cpu: cpu_model(),
        gemm_gflops: gemm_gflops(&prefill_shapes(text, prefill_rows), 5)?,
        memory_gbs: memory_gbs(),
    })
}
