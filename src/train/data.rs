//! The simulator's demo dataset, and OpenVLA's action tokenization of its targets.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::model::config::{ActionStatistics, DatasetStatistics};

/// The `dataset_statistics.json` (and `norm_stats`) key the simulator's dataset writer uses.
pub const STATS_KEY: &str = "sim_tabletop";
pub use crate::action::ACTION_DIM;
pub use crate::model::config::OPENVLA_IMAGE_SIZE as IMAGE_SIZE;
const FRAME_BYTES: usize = IMAGE_SIZE * IMAGE_SIZE * 3;

/// One `episodes.json` entry (the simulator's dataset writer makes them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    pub suite: String,
    pub seed: u64,
    pub instruction: String,
    pub start: usize,
    pub len: usize,
    pub success: bool,
}

/// `DIR/demos.safetensors` (frames memory-mapped), `episodes.json`, `dataset_statistics.json`.
pub struct Dataset {
    frames: MmapedSafetensors,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub episode_of: Vec<u32>,
    pub episodes: Vec<EpisodeInfo>,
    /// The `dataset_statistics.json` key trained on; also the checkpoint's `norm_stats` key
    /// (the `unnorm_key` a user names, as OpenVLA's `libero_spatial_no_noops`).
    pub stats_key: String,
    /// `dataset_statistics.json[stats_key]` verbatim: it becomes the checkpoint's `norm_stats`.
    pub stats_json: Value,
    pub stats: ActionStatistics,
    /// OFT's proprio per frame (`proprio` `[N, D]`), with its statistics, when recorded.
    pub proprio: Option<Proprio>,
}

/// The robot's state beside each frame, and how OFT normalizes it.
pub struct Proprio {
    pub rows: Vec<Vec<f32>>,
    pub stats: ActionStatistics,
}

impl Proprio {
    /// Row `i` as OFT's projector gets it: clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)
    /// where the mask is set (as the engine normalizes it).
    pub fn normalized(&self, i: usize) -> Vec<f32> {
        let s = &self.stats;
        self.rows[i]
            .iter()
            .enumerate()
            .map(|(d, &x)| {
                let masked = s
                    .mask
                    .as_ref()
                    .is_none_or(|m| m.get(d).copied().unwrap_or(true));
                let x = x as f64;
                let scaled = if masked {
                    2.0 * (x - s.q01[d]) / (s.q99[d] - s.q01[d] + 1e-8) - 1.0
                } else {
                    x
                };
                scaled.clamp(-1.0, 1.0) as f32
            })
            .collect()
    }
}

impl Dataset {
    /// `stats_key` picks the statistics; `None` takes the file's only key.
    pub fn open(dir: &Path, stats_key: Option<&str>) -> Result<Self> {
        let demos = dir.join("demos.safetensors");
        // SAFETY: the dataset is mapped read-only and must not change while training.
        let frames = unsafe { MmapedSafetensors::new(&demos) }
            .with_context(|| format!("cannot map {}", demos.display()))?;
        let shape = frames.get("images")?.shape().to_vec();
        if shape.len() != 4 || shape[1..] != [IMAGE_SIZE, IMAGE_SIZE, 3] {
            bail!(
                "{}: images has shape {shape:?}, expected [N, {IMAGE_SIZE}, {IMAGE_SIZE}, 3] u8",
                demos.display()
            );
        }
        let n = shape[0];
        let actions = frames.load("actions", &Device::Cpu)?;
        if actions.dims() != [n, ACTION_DIM] {
            bail!(
                "{}: actions has shape {:?}, expected [{n}, {ACTION_DIM}]",
                demos.display(),
                actions.dims()
            );
        }
        let actions = actions
            .to_dtype(candle_core::DType::F32)?
            .to_vec2::<f32>()?
            .into_iter()
            .map(|row| {
                let mut a = [0f32; ACTION_DIM];
                a.copy_from_slice(&row);
                a
            })
            .collect();
        let episode_of = frames.load("episode", &Device::Cpu)?.to_vec1::<u32>()?;
        let episodes: Vec<EpisodeInfo> = read_json(&dir.join("episodes.json"))?;
        for (e, ep) in episodes.iter().enumerate() {
            if ep.start + ep.len > n
                || episode_of[ep.start..ep.start + ep.len]
                    .iter()
                    .any(|&x| x as usize != e)
            {
                bail!(
                    "episodes.json[{e}]: frames {}..{} are not episode {e}",
                    ep.start,
                    ep.start + ep.len
                );
            }
        }
        let all_stats: BTreeMap<String, Value> = read_json(&dir.join("dataset_statistics.json"))?;
        let (stats_key, stats_json) = pick_statistics(all_stats, stats_key)
            .with_context(|| format!("{}/dataset_statistics.json", dir.display()))?;
        let parsed: DatasetStatistics = serde_json::from_value(stats_json.clone())
            .with_context(|| format!("dataset_statistics.json[{stats_key:?}]"))?;
        let proprio = read_proprio(&frames, n, parsed.proprio)
            .with_context(|| format!("{}: proprio", demos.display()))?;
        Ok(Self {
            frames,
            actions,
            episode_of,
            episodes,
            stats_key,
            stats_json,
            stats: parsed.action,
            proprio,
        })
    }

    /// The last frame of frame `i`'s episode (an action chunk stops there).
    pub fn episode_last(&self, i: usize) -> usize {
        let e = &self.episodes[self.episode_of[i] as usize];
        e.start + e.len - 1
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Frame `i`, RGB, row-major `[224, 224, 3]`.
    pub fn frame(&self, i: usize) -> Result<&[u8]> {
        let view = self.frames.get("images")?;
        Ok(&view.data()[i * FRAME_BYTES..(i + 1) * FRAME_BYTES])
    }

    pub fn instruction(&self, i: usize) -> &str {
        &self.episodes[self.episode_of[i] as usize].instruction
    }
}

/// The `proprio` tensor, when the dataset has one (then its statistics must be there too).
fn read_proprio(
    frames: &MmapedSafetensors,
    n: usize,
    stats: Option<ActionStatistics>,
) -> Result<Option<Proprio>> {
    if frames.get("proprio").is_err() {
        return Ok(None);
    }
    let rows = frames
        .load("proprio", &Device::Cpu)?
        .to_dtype(candle_core::DType::F32)?
        .to_vec2::<f32>()?;
    let dim = rows.first().map_or(0, Vec::len);
    if rows.len() != n {
        bail!("{} rows for {n} frames", rows.len());
    }
    let stats = stats.context("dataset_statistics.json has no proprio statistics")?;
    if stats.q01.len() != dim || stats.q99.len() != dim {
        bail!("{dim} values a row, statistics for {}", stats.q01.len());
    }
    Ok(Some(Proprio { rows, stats }))
}

/// The statistics under `key`, or the only ones there are.
fn pick_statistics(mut all: BTreeMap<String, Value>, key: Option<&str>) -> Result<(String, Value)> {
    let keys = || all.keys().cloned().collect::<Vec<_>>().join(", ");
    match key {
        Some(k) => {
            let known = keys();
            let stats = all
                .remove(k)
                .with_context(|| format!("no statistics under {k:?}; the file has: {known}"))?;
            Ok((k.to_string(), stats))
        }
        None if all.len() == 1 => Ok(all.pop_first().expect("one entry")),
        None => bail!(
            "statistics under several keys ({}): choose one with --stats-key",
            keys()
        ),
    }
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("cannot parse {}", path.display()))
}

/// OpenVLA's ActionTokenizer, the inverse of `ActionDecoder`: q01/q99-normalize (clipped to
/// [-1, 1]) where the mask is set, keep raw elsewhere, `digitize` against `linspace(-1, 1, bins)`
/// and count back from the end of the base vocabulary.
pub fn action_tokens(
    action: &[f32],
    stats: &ActionStatistics,
    base_vocab: usize,
    bins: usize,
) -> Vec<u32> {
    action
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let x = x as f64;
            let masked = stats
                .mask
                .as_ref()
                .is_none_or(|m| m.get(i).copied().unwrap_or(false));
            let a = match (masked, stats.q01.get(i), stats.q99.get(i)) {
                (true, Some(lo), Some(hi)) => 2.0 * (x - lo) / (hi - lo + 1e-8) - 1.0,
                _ => x,
            }
            .clamp(-1.0, 1.0);
            // np.digitize: the number of edges <= a, in 1..=bins after the clip.
            let digitized = (0..bins)
                .filter(|&k| -1.0 + 2.0 * k as f64 / (bins - 1) as f64 <= a)
                .count()
                .max(1);
            (base_vocab - digitized) as u32
        })
        .collect()
}

/// Writes a dataset in the simulator's format, with its statistics computed from `actions`
/// (and `proprio`, a row per frame, when given).
pub fn write_dataset(
    dir: &Path,
    frames: &[u8],
    actions: &[[f32; ACTION_DIM]],
    proprio: Option<&[Vec<f32>]>,
    episodes: &[EpisodeInfo],
) -> Result<()> {
    let n = actions.len();
    if frames.len() != n * FRAME_BYTES {
        bail!("{} frame bytes for {n} actions", frames.len());
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut episode = vec![0u32; n];
    for (e, ep) in episodes.iter().enumerate() {
        episode[ep.start..ep.start + ep.len].fill(e as u32);
    }
    let flat: Vec<f32> = actions.iter().flatten().copied().collect();
    let mut tensors = HashMap::from([
        (
            "images".to_string(),
            Tensor::from_slice(frames, (n, IMAGE_SIZE, IMAGE_SIZE, 3), &Device::Cpu)?,
        ),
        (
            "actions".to_string(),
            Tensor::from_vec(flat, (n, ACTION_DIM), &Device::Cpu)?,
        ),
        (
            "episode".to_string(),
            Tensor::from_vec(episode, n, &Device::Cpu)?,
        ),
    ]);
    if let Some(rows) = proprio {
        let dim = rows.first().map_or(0, Vec::len);
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        tensors.insert(
            "proprio".to_string(),
            Tensor::from_vec(flat, (n, dim), &Device::Cpu)?,
        );
    }
    candle_core::safetensors::save(&tensors, dir.join("demos.safetensors"))?;
    std::fs::write(
        dir.join("episodes.json"),
        serde_json::to_string_pretty(episodes)?,
    )?;
    let action_rows: Vec<Vec<f32>> = actions.iter().map(|a| a.to_vec()).collect();
    let mut entry = json!({
        "action": column_statistics(&action_rows, [true, true, true, true, true, true, false].to_vec()),
        "num_transitions": n,
        "num_trajectories": episodes.len()});
    if let Some(rows) = proprio {
        let dim = rows.first().map_or(0, Vec::len);
        entry["proprio"] = column_statistics(rows, vec![true; dim]);
    }
    let stats = json!({ STATS_KEY: entry });
    std::fs::write(
        dir.join("dataset_statistics.json"),
        serde_json::to_string_pretty(&stats)?,
    )?;
    Ok(())
}

/// OpenVLA's statistics of each column: q01, q99, mean, std, min, max, and the mask.
fn column_statistics(rows: &[Vec<f32>], mask: Vec<bool>) -> Value {
    let dim = rows.first().map_or(0, Vec::len);
    let column = |d: usize| {
        let mut v: Vec<f64> = rows.iter().map(|a| a[d] as f64).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let stat = |f: &dyn Fn(&[f64]) -> f64| (0..dim).map(|d| f(&column(d))).collect::<Vec<_>>();
    let quantile = |q: f64| move |v: &[f64]| v[((v.len() - 1) as f64 * q).round() as usize];
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let std = |v: &[f64]| {
        let m = mean(v);
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    json!({
        "q01": stat(&quantile(0.01)), "q99": stat(&quantile(0.99)),
        "mean": stat(&mean), "std": stat(&std),
        "min": stat(&|v: &[f64]| v[0]), "max": stat(&|v: &[f64]| v[v.len() - 1]),
        "mask": mask})
}
