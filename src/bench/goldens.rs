//! `gvla check`: the golden fixtures on any device and dtype, so that a GPU build is judged
//! against the PyTorch reference the CPU tests hold it to, and VLA-Cache against full on it.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::DType;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::model::{Checkpoint, LoadOptions};
use crate::policy::{CacheMode, CacheOverrides, CacheState, Engine};
use crate::runtime::{ComputeDevice, EngineSpec};

/// The OpenVLA fixtures with a PyTorch reference (`tests/reference/make_fixtures.py`).
pub const VARIANTS: [&str; 3] = ["tiny-sharded", "tiny-gqa", "tiny-bf16-single"];

/// `reference/reference.json` of a fixture.
#[derive(Debug, Deserialize)]
pub struct Reference {
    pub instruction: String,
    pub unnorm_key: String,
    pub input_ids: Vec<u32>,
    /// Relative to the fixtures directory.
    pub frames: Vec<String>,
    pub steps: Vec<ReferenceStep>,
}

#[derive(Debug, Deserialize)]
pub struct ReferenceStep {
    pub token_ids: Vec<u32>,
    pub margin: f32,
    pub step_margins: Vec<f32>,
    pub action: Vec<f64>,
}

impl Reference {
    pub fn read(fixtures: &Path, variant: &str) -> Result<Self> {
        let path = fixtures.join(variant).join("reference/reference.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))
    }

    pub fn frames(&self, fixtures: &Path) -> Result<Vec<RgbImage>> {
        self.frames
            .iter()
            .map(|f| {
                let path = fixtures.join(f);
                Ok(image::open(&path)
                    .with_context(|| format!("cannot read {}", path.display()))?
                    .to_rgb8())
            })
            .collect()
    }
}

/// How close a dtype must come to the f32 reference.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Bounds {
    /// Tokens must equal the reference's where the reference's own top-1/top-2 margin is at
    /// least this (below it, rounding may rightly flip a near tie).
    pub clear_margin: f32,
    /// Per-token margins within this of the reference's.
    pub margin_error: f32,
}

impl Bounds {
    /// f32: the CPU tests' bounds. f16 / bf16: about twice what their 11 / 8 significand
    /// bits give on the CPU (f16: flips below 0.05, margins off by up to 0.06; bf16: flips
    /// up to 0.15, margins off by up to 0.36): the fixtures' random weights peak their logits
    /// (std ~8), which magnifies rounding far beyond a trained model's.
    pub fn for_dtype(dtype: DType) -> Self {
        match dtype {
            DType::F32 => Self {
                clear_margin: 1e-3,
                margin_error: 1e-3,
            },
            DType::F16 => Self {
                clear_margin: 0.1,
                margin_error: 0.12,
            },
            _ => Self {
                clear_margin: 0.3,
                margin_error: 0.6,
            },
        }
    }
}

#[derive(Debug, Serialize)]
pub struct VariantCheck {
    pub variant: String,
    pub frames: usize,
    /// Tokens compared: each step's up to its first that differs (the later ones are
    /// conditioned on another prefix), and how many of them equal the reference's.
    pub tokens: usize,
    pub tokens_equal: usize,
    /// Of those, the ones whose reference margin is clear, and how many equal.
    pub clear_tokens: usize,
    pub clear_tokens_equal: usize,
    /// The largest reference margin of a token decoded differently (0: none).
    pub max_flipped_margin: f32,
    /// Over the compared tokens.
    pub max_margin_error: f32,
    /// Over the frames whose 7 tokens all equal the reference's.
    pub max_action_error: f64,
    /// VLA-Cache on the repeated frame (fixture frames 2 and 3): reused patches, and the
    /// tokens full decodes on this device.
    pub cache_reused_patches: usize,
    pub cache_exact: bool,
    pub pass: bool,
}

#[derive(Debug, Serialize)]
pub struct GoldenReport {
    pub device: String,
    pub dtype: String,
    pub bounds: Bounds,
    pub variants: Vec<VariantCheck>,
    pub pass: bool,
}

fn engine(
    fixtures: &Path,
    variant: &str,
    reference: &Reference,
    device: ComputeDevice,
    dtype: DType,
    mode: CacheMode,
) -> Result<Engine> {
    let spec = EngineSpec {
        checkpoint: Some(fixtures.join(variant)),
        load: LoadOptions::float(dtype),
        device,
        cache: CacheOverrides {
            mode: Some(mode),
            ..Default::default()
        },
        preprocessing: Default::default(),
        unnorm_key: Some(reference.unnorm_key.clone()),
    };
    let ckpt = Checkpoint::open(&fixtures.join(variant))?;
    spec.build_from(&ckpt, &device.open()?)
}

/// Every variant's full steps against the reference, and VLA-Cache against full.
pub fn check(fixtures: &Path, device: ComputeDevice, dtype: DType) -> Result<GoldenReport> {
    let bounds = Bounds::for_dtype(dtype);
    let variants = VARIANTS
        .iter()
        .map(|variant| {
            check_variant(fixtures, variant, device, dtype, bounds)
                .with_context(|| format!("fixture {variant}"))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(GoldenReport {
        device: device.to_string(),
        dtype: format!("{dtype:?}").to_lowercase(),
        bounds,
        pass: variants.iter().all(|v| v.pass),
        variants,
    })
}

fn check_variant(
    fixtures: &Path,
    variant: &str,
    device: ComputeDevice,
    dtype: DType,
    bounds: Bounds,
) -> Result<VariantCheck> {
    let reference = Reference::read(fixtures, variant)?;
    let frames = reference.frames(fixtures)?;
    let mut full = engine(
        fixtures,
        variant,
        &reference,
        device,
        dtype,
        CacheMode::Full,
    )?;
    let mut check = VariantCheck {
        variant: variant.to_string(),
        frames: frames.len(),
        clear_tokens: 0,
        clear_tokens_equal: 0,
        tokens_equal: 0,
        max_flipped_margin: 0.0,
        tokens: 0,
        max_margin_error: 0.0,
        max_action_error: 0.0,
        cache_reused_patches: 0,
        cache_exact: false,
        pass: false,
    };
    let mut full_tokens = Vec::new();
    for (frame, expected) in frames.iter().zip(&reference.steps) {
        let report = full.step(frame, &reference.instruction)?;
        // A token decoded differently changes what every later token of the step is
        // conditioned on: the comparison stops after the first.
        for (i, &token) in report.token_ids.iter().enumerate() {
            let reference_margin = expected.step_margins.get(i).copied().unwrap_or(0.0);
            let equal = expected.token_ids.get(i) == Some(&token);
            check.tokens += 1;
            check.tokens_equal += usize::from(equal);
            check.max_margin_error = check
                .max_margin_error
                .max((report.token_margins[i] - reference_margin).abs());
            if reference_margin >= bounds.clear_margin {
                check.clear_tokens += 1;
                check.clear_tokens_equal += usize::from(equal);
            }
            if !equal {
                check.max_flipped_margin = check.max_flipped_margin.max(reference_margin);
                break;
            }
        }
        if report.token_ids == expected.token_ids {
            for (ours, theirs) in report.action.iter().zip(&expected.action) {
                check.max_action_error = check.max_action_error.max((ours - theirs).abs());
            }
        }
        full_tokens.push(report.token_ids);
    }
    let mut cached = engine(
        fixtures,
        variant,
        &reference,
        device,
        dtype,
        CacheMode::VlaCache,
    )?;
    cached.step(&frames[2], &reference.instruction)?;
    let repeated = cached.step(&frames[3], &reference.instruction)?;
    check.cache_reused_patches = repeated.reused_patches;
    check.cache_exact = repeated.cache_state == CacheState::Reused
        && repeated.reused_patches > 0
        && repeated.token_ids == full_tokens[3];
    check.pass = check.clear_tokens_equal == check.clear_tokens
        && check.max_margin_error <= bounds.margin_error
        && check.max_action_error < 1e-6
        && check.cache_exact;
    Ok(check)
}

/// The report as a Markdown table.
pub fn markdown(report: &GoldenReport) -> String {
    let mut s = format!(
        "goldens on {} in {} (tokens exact where the reference margin >= {}, margins within {}): {}\n\n",
        report.device,
        report.dtype,
        report.bounds.clear_margin,
        report.bounds.margin_error,
        if report.pass { "pass" } else { "FAIL" }
    );
    s.push_str("| fixture | clear tokens equal | tokens equal (to a step's first flip) | largest margin flipped | max margin error | max action error | cache: reused patches, tokens = full | pass |\n|---|---|---|---|---|---|---|---|\n");
    for v in &report.variants {
        s.push_str(&format!(
            "| {} | {}/{} | {}/{} | {:.3} | {:.2e} | {:.1e} | {}, {} | {} |\n",
            v.variant,
            v.clear_tokens_equal,
            v.clear_tokens,
            v.tokens_equal,
            v.tokens,
            v.max_flipped_margin,
            v.max_margin_error,
            v.max_action_error,
            v.cache_reused_patches,
            if v.cache_exact { "yes" } else { "no" },
            if v.pass { "yes" } else { "**no**" }
        ));
    }
    s
}
