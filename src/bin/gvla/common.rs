//! What several commands take: the model to load and the cache knobs over its defaults.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::DType;
use image::RgbImage;

use gated_vla::model::{LlmQuant, LoadOptions};
use gated_vla::node::params::{GuardValues, GUARD};
use gated_vla::policy::cache_config as knob;
use gated_vla::policy::cache_config::KnobValue;
use gated_vla::policy::{CacheMode, CacheOverrides, Engine, Sweep};
use gated_vla::preprocess::{ImagePipeline, Preprocessing};
use gated_vla::runtime::device::parse_dtype;
use gated_vla::runtime::{ComputeDevice, EngineSpec, GuardConfig};
use ros2_client::ParameterValue;

#[derive(clap::Args)]
pub struct ModelArgs {
    /// Checkpoint directory (Hugging Face layout). Default: the embedded demo checkpoint.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Key of norm_stats used to un-normalize actions (default: the only key).
    #[arg(long)]
    pub unnorm_key: Option<String>,
    #[command(flatten)]
    pub load: LoadArgs,
    /// How frames become the 224x224 input: hf_processor (PrismaticProcessor's PIL bicubic,
    /// as predict_action) or tf_eval (the LIBERO evaluation scripts' JPEG round trip and
    /// TensorFlow lanczos3 for frames of another size).
    #[arg(long, default_value = "hf_processor")]
    pub image_pipeline: ImagePipeline,
    /// Crop the centred 0.9 of the image area with TensorFlow's crop_and_resize (LIBERO
    /// checkpoints trained with random crops are evaluated so).
    #[arg(long)]
    pub center_crop: bool,
}

impl ModelArgs {
    pub fn preprocessing(&self) -> Preprocessing {
        Preprocessing {
            pipeline: self.image_pipeline,
            center_crop: self.center_crop,
        }
    }
}

/// Where and how the weights are held.
#[derive(clap::Args)]
pub struct LoadArgs {
    /// cpu, cuda or cuda:N (a GPU needs a binary built by launch_scripts/build_cuda.sh).
    #[arg(long, default_value = "cpu")]
    pub device: ComputeDevice,
    /// Compute dtype: f32, f16 or bf16; weights are converted at load. Default: f32 on the
    /// CPU, bf16 on a GPU (f32 with --quantize).
    #[arg(long, value_parser = dtype_arg)]
    pub dtype: Option<DType>,
    /// Quantize the LLM's linear layers and lm_head as they load: q8_0 or q4k (f32 only;
    /// towers and projector stay in float). A `gvla quantize` checkpoint needs none.
    #[arg(long)]
    pub quantize: Option<LlmQuant>,
}

impl LoadArgs {
    pub fn options(&self) -> LoadOptions {
        LoadOptions {
            dtype: self
                .dtype
                .unwrap_or(self.device.default_dtype(self.quantize.is_some())),
            quantize: self.quantize,
        }
    }
}

/// The cache knobs as flags (`--margin-threshold`, ...), made from the policy's table
/// (`policy::cache_config`): the names, help and ranges the node's parameters have. The
/// cache mode is each command's own (`--mode`, `--modes`).
#[derive(Clone, Default)]
pub struct CacheKnobs {
    given: CacheOverrides,
}

fn knob_flags() -> impl Iterator<Item = &'static knob::Knob> {
    knob::KNOBS
        .iter()
        .copied()
        .filter(|k| k.name != knob::MODE.name)
}

/// A flag's value, refused with the reason if it is not one the knob takes.
fn knob_value(knob: &'static knob::Knob, text: &str) -> Result<KnobValue> {
    let value = knob.checked(knob.kind.parse(text)?)?;
    CacheOverrides::default().set(knob.name, &value)?;
    Ok(value)
}

impl clap::Args for CacheKnobs {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        knob_flags().fold(cmd, |cmd, k| {
            cmd.arg(
                clap::Arg::new(k.name)
                    .long(k.flag())
                    .value_name(k.name.to_uppercase())
                    .help(knob::help(k))
                    .value_parser(move |text: &str| {
                        knob_value(k, text).map_err(|e| format!("{e:#}"))
                    }),
            )
        })
    }

    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        Self::augment_args(cmd)
    }
}

impl clap::FromArgMatches for CacheKnobs {
    fn from_arg_matches(matches: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let mut knobs = Self::default();
        knobs.update_from_arg_matches(matches)?;
        Ok(knobs)
    }

    fn update_from_arg_matches(&mut self, matches: &clap::ArgMatches) -> Result<(), clap::Error> {
        for k in knob_flags() {
            if let Some(value) = matches.get_one::<KnobValue>(k.name) {
                // The parser checked it already.
                self.given.set(k.name, value).map_err(|e| {
                    clap::Error::raw(
                        clap::error::ErrorKind::ValueValidation,
                        format!("--{}: {e:#}\n", k.flag()),
                    )
                })?;
            }
        }
        Ok(())
    }
}

impl CacheKnobs {
    /// The knobs given; the rest take the checkpoint family's defaults.
    pub fn overrides(&self, mode: Option<CacheMode>) -> CacheOverrides {
        CacheOverrides {
            mode,
            ..self.given.clone()
        }
    }
}

/// Gated runs beyond the paper's gate, for the commands that compare runs (replay, sim eval).
#[derive(clap::Args)]
pub struct GateRunArgs {
    /// θ_m values for runs with same-step verification (gate_mode verify).
    #[arg(long, value_delimiter = ',')]
    pub verify_thresholds: Vec<f32>,
    /// Target gate rates for runs with the quantile θ_m (margin_threshold_mode quantile).
    #[arg(long, value_delimiter = ',')]
    pub target_gate_rates: Vec<f32>,
}

/// A named dtype (the CLI's default is the flag left out, not `auto`).
pub fn dtype_arg(s: &str) -> Result<DType, String> {
    match parse_dtype(s) {
        Ok(Some(dtype)) => Ok(dtype),
        Ok(None) => Err("leave --dtype out for the device's default".into()),
        Err(e) => Err(e.to_string()),
    }
}

impl GateRunArgs {
    /// The runs of a comparison: `modes`, the paper's gate at each of `thresholds`, and
    /// these gates.
    pub fn sweep(&self, modes: Vec<CacheMode>, thresholds: Vec<f32>) -> Sweep {
        Sweep {
            modes,
            thresholds,
            verify_thresholds: self.verify_thresholds.clone(),
            target_gate_rates: self.target_gate_rates.clone(),
        }
    }
}

pub fn engine_spec(model: &ModelArgs, knobs: &CacheKnobs, mode: Option<CacheMode>) -> EngineSpec {
    EngineSpec {
        checkpoint: model.checkpoint.clone(),
        load: model.load.options(),
        device: model.load.device,
        cache: knobs.overrides(mode),
        preprocessing: model.preprocessing(),
        unnorm_key: model.unnorm_key.clone(),
    }
}

pub fn load_engine(model: &ModelArgs, knobs: &CacheKnobs, mode: CacheMode) -> Result<Engine> {
    engine_spec(model, knobs, Some(mode)).build()
}

pub fn read_image(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(img.to_rgb8())
}

/// The node's action guard, as replay and the simulator apply it: what the node would
/// publish. Its flags are the node's guard parameters (`node::params::GUARD`): their names,
/// descriptions and parsing, with gvla's defaults and ranges.
#[derive(Clone)]
pub struct GuardArgs {
    values: GuardValues,
}

impl clap::Args for GuardArgs {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        GUARD.iter().fold(cmd, |cmd, g| {
            cmd.arg(
                clap::Arg::new(g.name)
                    .long(g.flag())
                    .value_name(g.name.to_uppercase())
                    .help(g.help())
                    .allow_hyphen_values(g.is_list())
                    .value_parser(move |text: &str| g.value(text)),
            )
        })
    }

    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        Self::augment_args(cmd)
    }
}

impl clap::FromArgMatches for GuardArgs {
    fn from_arg_matches(matches: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let mut args = Self {
            values: GuardValues::gvla_default(),
        };
        args.update_from_arg_matches(matches)?;
        Ok(args)
    }

    fn update_from_arg_matches(&mut self, matches: &clap::ArgMatches) -> Result<(), clap::Error> {
        for g in GUARD {
            if let Some(value) = matches.get_one::<ParameterValue>(g.name) {
                // The parser checked it already.
                self.values.set(g.name, value).map_err(|e| {
                    clap::Error::raw(
                        clap::error::ErrorKind::ValueValidation,
                        format!("--{}: {e}\n", g.flag()),
                    )
                })?;
            }
        }
        self.values.check().map_err(|e| {
            clap::Error::raw(clap::error::ErrorKind::ValueValidation, format!("{e}\n"))
        })
    }
}

impl GuardArgs {
    pub fn config(&self) -> GuardConfig {
        self.values.config(None)
    }
}

#[cfg(test)]
mod tests {
    use clap::{Args, FromArgMatches};

    use super::*;
    use gated_vla::action::ACTION_DIM;
    use gated_vla::runtime::Violation;

    fn guard(args: &[&str]) -> Result<GuardArgs, clap::Error> {
        let cmd = GuardArgs::augment_args(clap::Command::new("gvla"));
        let matches =
            cmd.try_get_matches_from(std::iter::once("gvla").chain(args.iter().copied()))?;
        GuardArgs::from_arg_matches(&matches)
    }

    #[test]
    fn with_no_flags_the_guard_takes_the_tables_gvla_defaults() {
        let args = guard(&[]).unwrap();
        assert_eq!(args.values, GuardValues::gvla_default());
        let c = args.config();
        assert_eq!(
            (c.action_dim, c.stale_timeout, c.action_scale),
            (ACTION_DIM, 0.0, 1.0)
        );
        assert_eq!(
            (c.on_violation, c.low, c.high),
            (Violation::Clip, None, None)
        );
        assert!(c.workspace.is_none());
    }

    #[test]
    fn flags_parse_as_the_node_parses_its_parameters_in_gvlas_ranges() {
        let args = guard(&[
            "--stale-image-timeout",
            "5000",
            "--action-low",
            "-1,-1,-1,-1,-1,-1,0",
            "--limit-violation",
            "refuse",
        ])
        .unwrap();
        let c = args.config();
        assert_eq!(
            (c.stale_timeout, c.on_violation),
            (5000.0, Violation::Refuse)
        );
        assert_eq!(c.low, Some(vec![-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 0.0]));
        let refused = |args: &[&str]| guard(args).err().expect("refused").to_string();
        assert!(refused(&["--action-scale", "2"]).contains("action_scale 2 is outside [0, 1]"));
        assert!(refused(&["--stale-image-timeout=-1"]).contains("outside [0, inf]"));
        assert!(refused(&["--action-high", "1,2"]).contains("must hold 7 values"));
        assert!(refused(&["--limit-violation", "wrap"]).contains("unknown limit violation"));
        // Across flags, as the node checks its parameters.
        let crossed = refused(&["--action-low=0,0,0,0,0,0,0", "--action-high=1,1,-1,1,1,1,1"]);
        assert!(
            crossed.contains("action_low[2] 0 is above action_high[2] -1"),
            "{crossed}"
        );
    }
}
