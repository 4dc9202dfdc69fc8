//! Expert demos and their on-disk dataset: `demos.safetensors` (`images` u8 \[N,224,224,3\],
//! `actions` f32 \[N,7\] raw, `episode` u32 \[N\]), `episodes.json` and OpenVLA's
//! `dataset_statistics.json`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::expert::{Expert, Phase};
use super::render::{Renderer, SIZE};
use super::scene::MAX_STEP;
use super::tasks::{Suite, Task};
use super::DATASET_NAME;
use crate::action::{ACTION_DIM, GRIPPER};
use crate::synthetic::SplitMix;

/// One expert episode: the frames it saw and the actions it took.
pub struct Demo {
    pub task: Task,
    pub frames: Vec<RgbImage>,
    pub actions: Vec<[f64; ACTION_DIM]>,
    pub phases: Vec<Phase>,
    pub success: bool,
}

/// Runs the expert on `suite`'s task for `seed` until success or the step limit.
pub fn record(suite: Suite, seed: u64) -> Demo {
    record_perturbed(suite, seed, 0.0)
}

/// As `record`, but on a share `perturb` of the steps the arm executes the expert's action
/// plus up to a full step of noise per axis, while the demo keeps the expert's clean action
/// (DART, Laskey et al. 2017): the demos then show how to recover from the states a slightly
/// wrong policy drives into, which clean demos never visit. The gripper is never perturbed.
pub fn record_perturbed(suite: Suite, seed: u64, perturb: f32) -> Demo {
    let task = suite.task(seed);
    let mut scene = task.scene.clone();
    let mut renderer = Renderer::new(&scene, seed);
    let mut expert = Expert::new(seed);
    let mut noise = SplitMix::new(seed ^ 0xDA27_0000_0015_E000);
    let (mut frames, mut actions, mut phases) = (Vec::new(), Vec::new(), Vec::new());
    let mut success = false;
    while !success && frames.len() < task.max_steps {
        frames.push(renderer.render(&scene));
        let (action, phase) = expert.act(&task, &scene);
        let mut executed = action;
        if noise.uniform() < perturb {
            for delta in &mut executed[..3] {
                *delta += f64::from(MAX_STEP * (2.0 * noise.uniform() - 1.0));
            }
        }
        scene.step(&executed);
        actions.push(action);
        phases.push(phase);
        success = task.success(&scene);
    }
    Demo {
        task,
        frames,
        actions,
        phases,
        success,
    }
}

/// One `episodes.json` entry: the trainer reads the same type.
pub use crate::train::data::EpisodeInfo as EpisodeRecord;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionStatistics {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub mask: Vec<bool>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetStatistics {
    pub action: ActionStatistics,
    pub num_transitions: usize,
    pub num_trajectories: usize,
}

/// Linear-interpolated quantile of sorted values (numpy's default).
fn quantile(sorted: &[f32], q: f64) -> f32 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let t = (pos - lo as f64) as f32;
    sorted[lo] * (1.0 - t) + sorted[hi] * t
}

/// OpenVLA's statistics over raw actions; the gripper (last) dimension is not normalized.
pub fn statistics(actions: &[[f32; ACTION_DIM]], trajectories: usize) -> DatasetStatistics {
    let n = actions.len().max(1) as f64;
    let mut s = ActionStatistics {
        q01: vec![],
        q99: vec![],
        mean: vec![],
        std: vec![],
        min: vec![],
        max: vec![],
        mask: (0..ACTION_DIM).map(|d| d < GRIPPER).collect(),
    };
    for d in 0..ACTION_DIM {
        let mut v: Vec<f32> = actions.iter().map(|a| a[d]).collect();
        v.sort_by(f32::total_cmp);
        if v.is_empty() {
            v.push(0.0);
        }
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        s.q01.push(quantile(&v, 0.01));
        s.q99.push(quantile(&v, 0.99));
        s.mean.push(mean as f32);
        s.std.push(var.sqrt() as f32);
        s.min.push(v[0]);
        s.max.push(v[v.len() - 1]);
    }
    DatasetStatistics {
        action: s,
        num_transitions: actions.len(),
        num_trajectories: trajectories,
    }
}

/// Writes demos as they come: images stream to a scratch file, joined at `finish`.
pub struct DemoWriter {
    dir: PathBuf,
    scratch: PathBuf,
    images: BufWriter<File>,
    actions: Vec<[f32; ACTION_DIM]>,
    episode: Vec<u32>,
    episodes: Vec<EpisodeRecord>,
}

impl DemoWriter {
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let scratch = dir.join("images.partial");
        let images = BufWriter::new(
            File::create(&scratch)
                .with_context(|| format!("cannot create {}", scratch.display()))?,
        );
        Ok(Self {
            dir: dir.to_path_buf(),
            scratch,
            images,
            actions: Vec::new(),
            episode: Vec::new(),
            episodes: Vec::new(),
        })
    }

    pub fn push(&mut self, demo: &Demo) -> Result<()> {
        let index = self.episodes.len() as u32;
        self.episodes.push(EpisodeRecord {
            suite: demo.task.suite.as_str().to_string(),
            seed: demo.task.seed,
            instruction: demo.task.instruction.clone(),
            start: self.actions.len(),
            len: demo.frames.len(),
            success: demo.success,
        });
        for (frame, action) in demo.frames.iter().zip(&demo.actions) {
            self.images.write_all(frame.as_raw())?;
            self.actions.push(action.map(|a| a as f32));
            self.episode.push(index);
        }
        Ok(())
    }

    /// Writes the three files; returns the statistics.
    pub fn finish(self) -> Result<DatasetStatistics> {
        let Self {
            dir,
            scratch,
            images,
            actions,
            episode,
            episodes,
        } = self;
        images
            .into_inner()
            .context("flushing the image scratch file")?;
        let n = actions.len();
        let frame = (SIZE * SIZE * 3) as usize;
        let action_bytes: Vec<u8> = actions
            .iter()
            .flatten()
            .flat_map(|a| a.to_le_bytes())
            .collect();
        let episode_bytes: Vec<u8> = episode.iter().flat_map(|e| e.to_le_bytes()).collect();
        let image_end = n * frame;
        let action_end = image_end + action_bytes.len();
        let header = serde_json::json!({
            "images": {"dtype": "U8", "shape": [n, SIZE, SIZE, 3], "data_offsets": [0, image_end]},
            "actions": {"dtype": "F32", "shape": [n, ACTION_DIM], "data_offsets": [image_end, action_end]},
            "episode": {"dtype": "U32", "shape": [n],
                        "data_offsets": [action_end, action_end + episode_bytes.len()]},
        });
        let mut header = serde_json::to_vec(&header)?;
        // Data starts 8-byte aligned.
        header.resize(header.len().div_ceil(8) * 8, b' ');
        let path = dir.join("demos.safetensors");
        let mut out = BufWriter::new(
            File::create(&path).with_context(|| format!("cannot create {}", path.display()))?,
        );
        out.write_all(&(header.len() as u64).to_le_bytes())?;
        out.write_all(&header)?;
        std::io::copy(&mut File::open(&scratch)?, &mut out)?;
        out.write_all(&action_bytes)?;
        out.write_all(&episode_bytes)?;
        out.into_inner().context("flushing demos.safetensors")?;
        std::fs::remove_file(&scratch)?;

        std::fs::write(
            dir.join("episodes.json"),
            serde_json::to_string_pretty(&episodes)?,
        )?;
        let stats = statistics(&actions, episodes.len());
        let all = BTreeMap::from([(DATASET_NAME, &stats)]);
        std::fs::write(
            dir.join("dataset_statistics.json"),
            serde_json::to_string_pretty(&all)?,
        )?;
        Ok(stats)
    }
}
