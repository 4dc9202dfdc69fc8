//! Quantized LLM weights on the golden fixtures: closeness to the reference, the quantized
//! checkpoint `gvla quantize` writes, and the shapes and settings that are refused.

mod common;

use candle_core::{DType, Device};
use gated_vla::model::quant::write_quantized_checkpoint;
use gated_vla::model::{Checkpoint, LlmQuant, LoadOptions, OpenVla};
use gated_vla::policy::{CacheMode, Engine, EngineConfig, StepReport};

use common::{fixtures, frames, mode, reference, VARIANTS};

fn load(
    dir: &std::path::Path,
    quantize: Option<LlmQuant>,
) -> anyhow::Result<(Checkpoint, OpenVla)> {
    let ckpt = Checkpoint::open(dir)?;
    let options = LoadOptions {
        dtype: DType::F32,
        quantize,
    };
    let model = OpenVla::load(&ckpt, &options, &Device::Cpu)?;
    Ok((ckpt, model))
}

fn run_full(variant: &str, dir: &std::path::Path, quantize: Option<LlmQuant>) -> Vec<StepReport> {
    let (ckpt, model) = load(dir, quantize).unwrap();
    let reference = reference(variant);
    let config = EngineConfig {
        cache: mode(CacheMode::Full),
        preprocessing: Default::default(),
        unnorm_key: Some(reference.unnorm_key.clone()),
    };
    let mut engine = Engine::new(model, &ckpt, config).unwrap();
    frames(&reference)
        .iter()
        .map(|f| engine.step(f, &reference.instruction).unwrap())
        .collect()
}

/// q8_0 keeps every token that the reference decided by a clear margin: greedy decoding
/// follows the reference while the tokens so far agree, and a token whose reference top-1/top-2
/// margin is at least 0.1 must then agree too (a near-tie may flip, and what follows it with).
#[test]
fn q8_0_tracks_the_reference_tokens_and_margins() {
    for variant in VARIANTS {
        let reference = reference(variant);
        let steps = run_full(variant, &fixtures().join(variant), Some(LlmQuant::Q8_0));
        assert_eq!(steps.len(), reference.steps.len(), "{variant}");
        let (mut decided, mut agree, mut tokens) = (0, 0, 0);
        let mut margin_error = 0f32;
        for (ours, theirs) in steps.iter().zip(&reference.steps) {
            assert_eq!(ours.token_ids.len(), theirs.token_ids.len(), "{variant}");
            assert_eq!(
                theirs.step_margins.len(),
                theirs.token_ids.len(),
                "{variant}"
            );
            for (j, (a, b)) in ours.token_ids.iter().zip(&theirs.token_ids).enumerate() {
                if theirs.step_margins[j] >= 0.1 {
                    assert_eq!(
                        a, b,
                        "{variant}: token {j} of margin {}",
                        theirs.step_margins[j]
                    );
                    decided += 1;
                }
                if a != b {
                    break;
                }
            }
            tokens += ours.token_ids.len();
            agree += ours
                .token_ids
                .iter()
                .zip(&theirs.token_ids)
                .filter(|(a, b)| a == b)
                .count();
            margin_error += (ours.margin - theirs.margin).abs();
        }
        let agreement = agree as f64 / tokens as f64;
        let margin_error = margin_error / steps.len() as f32;
        println!(
            "{variant}: q8_0 keeps {decided} decided tokens; token agreement {agreement:.3}, \
             mean |margin error| {margin_error:.4}"
        );
        assert!(
            decided >= tokens / 3,
            "{variant}: only {decided} decided tokens checked"
        );
        assert!(
            agreement >= 0.7,
            "{variant}: q8_0 token agreement {agreement}"
        );
        assert!(
            margin_error < 0.05,
            "{variant}: q8_0 margin error {margin_error}"
        );
    }
}

#[test]
fn a_quantized_checkpoint_loads_without_requantizing_and_equals_quantizing_at_load() {
    let variant = "tiny-sharded";
    let out = tempfile::tempdir().unwrap();
    let float_dir = fixtures().join(variant);
    let written = write_quantized_checkpoint(
        &Checkpoint::open(&float_dir).unwrap(),
        out.path(),
        LlmQuant::Q8_0,
    )
    .unwrap();
    // 4 layers x 7 projections + lm_head.
    assert_eq!(written.quantized_tensors, 29);

    let (ckpt, model) = load(out.path(), None).unwrap();
    assert!(ckpt.quantized_llm.is_some());
    assert_eq!(model.quantization, Some(LlmQuant::Q8_0));
    let (_, float_model) = load(&float_dir, None).unwrap();
    assert!(
        model.weight_bytes < float_model.weight_bytes,
        "{} vs {}",
        model.weight_bytes,
        float_model.weight_bytes
    );
    // The float file holds no quantized tensor: loading cannot have quantized anything.
    let floats = std::fs::read(out.path().join("model.safetensors")).unwrap();
    let floats = safetensors::SafeTensors::deserialize(&floats).unwrap();
    let llm_linear = |n: &str| {
        n.starts_with("language_model.") && (n.contains("_proj.") || n.contains("lm_head"))
    };
    assert!(floats.names().iter().all(|n| !llm_linear(n)));
    assert!(floats.names().iter().any(|n| n.contains("embed_tokens")));

    let stored = run_full(variant, out.path(), None);
    let at_load = run_full(variant, &float_dir, Some(LlmQuant::Q8_0));
    for (a, b) in stored.iter().zip(&at_load) {
        assert_eq!(a.token_ids, b.token_ids);
        assert_eq!(a.margin, b.margin);
    }
    // Asking for the type it holds is fine; another type needs the float checkpoint.
    assert!(load(out.path(), Some(LlmQuant::Q8_0)).is_ok());
    let err = format!("{:#}", load(out.path(), Some(LlmQuant::Q4k)).err().unwrap());
    assert!(err.contains("holds q8_0 blocks"), "{err}");
    let err = write_quantized_checkpoint(&ckpt, &out.path().join("again"), LlmQuant::Q8_0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("quantized already"), "{err}");
}

#[test]
fn bf16_tensors_stay_bf16_in_a_quantized_checkpoint() {
    let out = tempfile::tempdir().unwrap();
    let dir = fixtures().join("tiny-bf16-single");
    write_quantized_checkpoint(&Checkpoint::open(&dir).unwrap(), out.path(), LlmQuant::Q8_0)
        .unwrap();
    let floats = std::fs::read(out.path().join("model.safetensors")).unwrap();
    let floats = safetensors::SafeTensors::deserialize(&floats).unwrap();
    let embed = floats
        .tensor("language_model.model.embed_tokens.weight")
        .unwrap();
    assert_eq!(embed.dtype(), safetensors::Dtype::BF16);
    for file in ["config.json", "tokenizer.json", "preprocessor_config.json"] {
        assert!(out.path().join(file).is_file(), "{file} not copied");
    }
}

#[test]
fn shapes_and_settings_that_cannot_quantize_are_refused_clearly() {
    let dir = fixtures().join("tiny-sharded");
    let ckpt = Checkpoint::open(&dir).unwrap();
    let options = LoadOptions {
        dtype: DType::F16,
        quantize: Some(LlmQuant::Q8_0),
    };
    let err = format!(
        "{:#}",
        OpenVla::load(&ckpt, &options, &Device::Cpu).err().unwrap()
    );
    assert!(err.contains("f32 activations"), "{err}");
}

/// The fixtures' LLM is 64 wide: q4k's 256-weight super-blocks do not fit, so every weight
/// takes q8_0, at load and in a written checkpoint, and the model runs as under q8_0.
#[test]
fn q4k_runs_where_its_blocks_do_not_fit_each_such_weight_in_q8_0() {
    let variant = "tiny-sharded";
    let dir = fixtures().join(variant);
    let q4k = run_full(variant, &dir, Some(LlmQuant::Q4k));
    let q8_0 = run_full(variant, &dir, Some(LlmQuant::Q8_0));
    for (a, b) in q4k.iter().zip(&q8_0) {
        assert_eq!(a.token_ids, b.token_ids);
        assert_eq!(a.margin, b.margin);
    }
    let out = tempfile::tempdir().unwrap();
    write_quantized_checkpoint(&Checkpoint::open(&dir).unwrap(), out.path(), LlmQuant::Q4k)
        .unwrap();
    let (_, model) = load(out.path(), None).unwrap();
    assert_eq!(model.quantization, Some(LlmQuant::Q4k));
    let stored = run_full(variant, out.path(), None);
    assert_eq!(stored[0].token_ids, q8_0[0].token_ids);
}
