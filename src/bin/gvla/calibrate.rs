//! `gvla calibrate`: θ_m from data, on a bag or on the simulator's expert episodes.

use gated_vla::ros::{IMAGE_TOPIC, INSTRUCTION_TOPIC, PROPRIO_TOPIC, WRIST_TOPIC};
use std::path::PathBuf;

use anyhow::{bail, Result};

use super::common::{load_engine, CacheKnobs, ModelArgs};
use gated_vla::policy::cache_config::SceneGate;
use gated_vla::policy::{CacheMode, StaticReference, Sweep};
use gated_vla::replay::bag::write::{write_episodes, Episode};
use gated_vla::replay::calibrate::{calibrate, Target, VariantGrid};
use gated_vla::replay::ReplayOptions;
use gated_vla::sim::tasks::Suite;
use gated_vla::sim::{dataset, SELECTION_SEEDS};

#[derive(clap::Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    cache: CacheKnobs,
    /// A recorded bag (as `gvla replay --bag`).
    #[arg(long, conflicts_with = "sim")]
    bag: Option<PathBuf>,
    /// Every instruction message of --bag starts a new episode (as `gvla replay`'s flag).
    #[arg(long)]
    episode_per_instruction: bool,
    /// Or the simulator's expert episodes of these suites, on the selection seeds.
    #[arg(long, value_delimiter = ',')]
    sim: Vec<Suite>,
    /// Expert episodes per suite (with --sim).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Episode i of each suite uses seed + i (with --sim; default: the selection seeds,
    /// never the evaluation ones).
    #[arg(long, default_value_t = SELECTION_SEEDS)]
    seed: u64,
    /// The lowest θ_m whose token agreement with full is at least this.
    #[arg(long, group = "target")]
    target_agreement: Option<f64>,
    /// The highest θ_m whose gate rate is at most this.
    #[arg(long, group = "target")]
    max_gate_rate: Option<f64>,
    /// The highest θ_m whose TFLOPs (prefill) are at most this share of full's.
    #[arg(long, group = "target")]
    max_tflops_ratio: Option<f64>,
    /// The θ_m grid.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.05,0.1,0.15,0.2,0.25,0.3,0.35,0.4,0.45,0.5,0.55,0.6,0.65,0.7,0.75,0.8,0.85,0.9,0.95"
    )]
    thresholds: Vec<f32>,
    /// Grid beside θ_m: the static references to try (default: --static-reference's only).
    #[arg(long, value_delimiter = ',')]
    static_references: Vec<StaticReference>,
    /// Grid beside θ_m: the reuse-age limits to try (default: --max-reuse-age's only).
    #[arg(long, value_delimiter = ',')]
    max_reuse_ages: Vec<usize>,
    /// Grid beside θ_m: the scene gates to try (default: --scene-gate's only).
    #[arg(long, value_delimiter = ',')]
    scene_gates: Vec<SceneGate>,
    /// Grid beside θ_m: the scene gate's thresholds, for the gates that are on
    /// (default: --scene-gate-threshold's only).
    #[arg(long, value_delimiter = ',')]
    scene_gate_thresholds: Vec<f32>,
    #[arg(long, default_value = "calibration")]
    out: PathBuf,
}

impl CalibrateArgs {
    fn grid(&self) -> VariantGrid {
        VariantGrid {
            static_references: self.static_references.clone(),
            max_reuse_ages: self.max_reuse_ages.clone(),
            scene_gates: self.scene_gates.clone(),
            scene_gate_thresholds: self.scene_gate_thresholds.clone(),
        }
    }

    fn target(&self) -> Result<Target> {
        match (
            self.target_agreement,
            self.max_gate_rate,
            self.max_tflops_ratio,
        ) {
            (Some(a), None, None) => Ok(Target::Agreement(a)),
            (None, Some(r), None) => Ok(Target::GateRate(r)),
            (None, None, Some(x)) => Ok(Target::MaxTflopsRatio(x)),
            _ => {
                bail!("give one target: --target-agreement, --max-gate-rate or --max-tflops-ratio")
            }
        }
    }

    /// The bag to calibrate on: the one given, or the simulator's episodes written as one.
    fn bag(&self) -> Result<PathBuf> {
        if let Some(bag) = &self.bag {
            return Ok(bag.clone());
        }
        if self.sim.is_empty() {
            bail!("give --bag BAG or --sim SUITES");
        }
        let episodes: Vec<Episode> = self
            .sim
            .iter()
            .flat_map(|&suite| {
                (0..self.episodes).map(move |i| {
                    let demo = dataset::record(suite, self.seed + i as u64);
                    Episode {
                        instruction: demo.task.instruction,
                        frames: demo.frames,
                    }
                })
            })
            .collect();
        std::fs::create_dir_all(&self.out)?;
        let path = self.out.join("sim_episodes.mcap");
        write_episodes(&path, &episodes, IMAGE_TOPIC, INSTRUCTION_TOPIC)?;
        Ok(path)
    }
}

pub fn calibrate_cmd(args: CalibrateArgs) -> Result<()> {
    let target = args.target()?;
    let bag = args.bag()?;
    let mut engine = load_engine(&args.model, &args.cache, CacheMode::Gated)?;
    let opts = ReplayOptions {
        bag,
        out: args.out.join("replay"),
        sweep: Sweep {
            modes: vec![CacheMode::Gated],
            thresholds: args.thresholds.clone(),
            ..Sweep::default()
        },
        trace_threshold: 0.65,
        image_topic: None,
        instruction_topic: INSTRUCTION_TOPIC.into(),
        wrist_topic: WRIST_TOPIC.into(),
        proprio_topic: PROPRIO_TOPIC.into(),
        max_sync_skew: 0.1,
        instruction: None,
        episode_per_instruction: args.episode_per_instruction,
        max_image_pixels: 4096 * 4096,
        cache: engine.cache_config().clone(),
        guard: gated_vla::sim::eval::default_guard(),
        overlays: None,
    };
    let (calibration, files) = calibrate(&mut engine, &opts, &args.grid(), target, &args.out)?;
    match calibration.margin_threshold {
        Some(t) => eprintln!(
            "θ_m = {t} ({}) meets {target:?} over {} steps",
            calibration.selection.stale.label(),
            calibration.steps
        ),
        None => eprintln!("no θ_m of the grid meets {target:?}"),
    }
    for f in files {
        eprintln!("wrote {}", f.display());
    }
    Ok(())
}
