//! `gvla predict`: the actions of consecutive frames of one episode, one JSON step record
//! per frame.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};

use super::common::{load_engine, read_image, CacheKnobs, ModelArgs};
use gated_vla::action::ACTION_DIM;
use gated_vla::policy::CacheMode;
use gated_vla::runtime::{
    self, Clock, Companions, FrameStamp, GuardConfig, Stamped, StepClock, StepController, StepInput,
};
use gated_vla::sim::demo_episode;

#[derive(clap::Args)]
pub struct PredictArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// full, vla_cache or gated.
    #[arg(long, default_value = "full")]
    mode: CacheMode,
    #[command(flatten)]
    cache: CacheKnobs,
    /// The task (default with the demo checkpoint: its demo instruction).
    #[arg(long)]
    instruction: Option<String>,
    /// OpenVLA-OFT: the wrist image of each frame, in order (repeat the flag).
    #[arg(long)]
    wrist: Vec<PathBuf>,
    /// OpenVLA-OFT: raw proprio of each frame as comma-separated numbers (repeat the flag,
    /// or give it once for every frame).
    #[arg(long, allow_hyphen_values = true)]
    proprio: Vec<String>,
    /// Consecutive frames of one episode (default with the demo checkpoint: its demo frames).
    images: Vec<PathBuf>,
}

pub fn predict(args: PredictArgs) -> Result<()> {
    // The embedded checkpoint's demo episode fills in what is not given.
    let demo = args.model.checkpoint.is_none().then(demo_episode);
    let instruction = match (&args.instruction, &demo) {
        (Some(text), _) => text.clone(),
        (None, Some(demo)) => demo.instruction.clone(),
        (None, None) => bail!("--instruction is required with --checkpoint"),
    };
    let frames = match (args.images.is_empty(), demo) {
        (false, _) => args
            .images
            .iter()
            .map(|p| read_image(p))
            .collect::<Result<Vec<_>>>()?,
        (true, Some(demo)) => demo.frames,
        (true, None) => bail!("no IMAGE given"),
    };
    let mut engine = load_engine(&args.model, &args.cache, args.mode)?;
    // What the node would publish from these frames, with no limits configured.
    let guard = GuardConfig {
        action_dim: ACTION_DIM,
        ..GuardConfig::default()
    };
    let controller = StepController::for_engine(&engine, guard, 0.0);
    let wrists = args
        .wrist
        .iter()
        .map(|p| read_image(p))
        .collect::<Result<Vec<_>>>()?;
    let proprio = args
        .proprio
        .iter()
        .map(|csv| parse_numbers(csv))
        .collect::<Result<Vec<_>>>()?;
    if !wrists.is_empty() && wrists.len() != frames.len() {
        bail!(
            "{} --wrist images for {} frames",
            wrists.len(),
            frames.len()
        );
    }
    if proprio.len() > 1 && proprio.len() != frames.len() {
        bail!(
            "{} --proprio vectors for {} frames (give one, or one per frame)",
            proprio.len(),
            frames.len()
        );
    }
    let needs = runtime::needs(&engine);
    if !wrists.is_empty() && !needs.wrist {
        bail!("--wrist given, but this checkpoint takes one camera image per step");
    }
    if !proprio.is_empty() && !needs.proprio {
        bail!("--proprio given, but this checkpoint takes no proprio");
    }
    for (i, frame) in frames.into_iter().enumerate() {
        let companions = Companions {
            wrist: wrists.get(i).map(|w| stamped(w.clone())),
            proprio: proprio
                .get(i)
                .or(proprio.first())
                .map(|p| stamped(Arc::from(p.as_slice()))),
        };
        let input = StepInput {
            source: FrameStamp::default(),
            camera: frame,
            companions: &companions,
            instruction: &instruction,
            ee_position: None,
        };
        let record = controller.step(&mut engine, input, &StepClock::Live(Clock::System))?;
        println!("{}", serde_json::to_string(&record.timed())?);
    }
    Ok(())
}

/// Given with the frame: stamped as it is.
fn stamped<T>(value: T) -> Stamped<T> {
    Stamped { stamp_ns: 0, value }
}

pub fn parse_numbers(csv: &str) -> Result<Vec<f64>> {
    csv.split(',')
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .with_context(|| format!("--proprio: {v:?} is not a number"))
        })
        .collect()
}
