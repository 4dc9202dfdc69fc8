//! Which frames train and which are held out, the order an epoch visits them, and their
//! prompts and target tokens as batches.

use std::borrow::Cow;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};

use super::data::{action_tokens, Dataset, ACTION_DIM, IMAGE_SIZE};
use super::net::Batch;
use super::{permutation, BINS, MAX_EVAL_FRAMES};
use crate::model::{OpenVlaConfig, PromptTokenizer};
use crate::preprocess::shifted_crop;

/// The frames a run trains and evaluates on, with their token sequences.
pub(super) struct Samples<'a> {
    dataset: &'a Dataset,
    /// Per episode: the prompt ids, starting with BOS and ending with "▁".
    prompts: Vec<Vec<u32>>,
    /// Per frame: the 7 target action tokens.
    targets: Vec<Vec<u32>>,
    patches: usize,
    /// OpenVLA's random-crop augmentation: the area each training frame's crop keeps.
    crop_area: Option<f32>,
}

/// Where a batch's frames are cropped when training with random crops: the training frames
/// at shifts drawn for them, the held-out ones in the centre, as the node's `center_crop`.
pub(super) enum Crops {
    Centre,
    Shifted(Vec<(f32, f32)>),
}

impl<'a> Samples<'a> {
    /// Every episode's prompt and every frame's target tokens.
    pub(super) fn new(
        dataset: &'a Dataset,
        tokenizer: &PromptTokenizer,
        base_vocab: usize,
        config: &OpenVlaConfig,
        crop_area: Option<f32>,
    ) -> Result<Self> {
        Ok(Self {
            dataset,
            prompts: dataset
                .episodes
                .iter()
                .map(|e| tokenizer.encode(&e.instruction))
                .collect::<Result<Vec<_>>>()?,
            targets: dataset
                .actions
                .iter()
                .map(|a| action_tokens(a, &dataset.stats, base_vocab, BINS))
                .collect(),
            patches: config.vision_towers()?[0].num_patches(),
            crop_area,
        })
    }

    /// Frame `i` as the towers get it: cropped (when training with crops) at `shift`.
    fn pixels(&self, i: usize, shift: (f32, f32)) -> Result<Cow<'a, [u8]>> {
        let frame = self.dataset.frame(i)?;
        let Some(area) = self.crop_area else {
            return Ok(Cow::Borrowed(frame));
        };
        let side = IMAGE_SIZE as u32;
        let image = image::RgbImage::from_raw(side, side, frame.to_vec())
            .expect("a dataset frame is 224 x 224 x 3");
        Ok(Cow::Owned(
            shifted_crop(&image, area, shift, side).into_raw(),
        ))
    }

    pub(super) fn batch(&self, frames: &[usize], crops: &Crops, device: &Device) -> Result<Batch> {
        let text: Vec<Vec<u32>> = frames
            .iter()
            .map(|&i| {
                let prompt = &self.prompts[self.dataset.episode_of[i] as usize];
                // The last action token is only predicted, never an input.
                let inputs = &self.targets[i][..ACTION_DIM - 1];
                prompt.iter().chain(inputs).copied().collect()
            })
            .collect();
        let text_len = text.iter().map(Vec::len).max().unwrap_or(0);
        let seq = self.patches + text_len;
        let mut ids = Vec::with_capacity(frames.len() * text_len);
        let mut rows = Vec::new();
        let mut targets = Vec::new();
        let mut pixels = Vec::with_capacity(frames.len() * IMAGE_SIZE * IMAGE_SIZE * 3);
        for (b, (&i, t)) in frames.iter().zip(&text).enumerate() {
            let shift = match crops {
                Crops::Centre => (0.5, 0.5),
                Crops::Shifted(shifts) => shifts[b],
            };
            ids.extend(t.iter().copied().chain(std::iter::repeat(0)).take(text_len));
            // Text id k >= 1 sits at position patches + k: the last prompt row predicts token 0.
            let prompt_len = t.len() - (ACTION_DIM - 1);
            let first = b * seq + self.patches + prompt_len - 1;
            rows.extend((0..ACTION_DIM).map(|j| (first + j) as u32));
            targets.extend_from_slice(&self.targets[i]);
            pixels.extend_from_slice(&self.pixels(i, shift)?);
        }
        let n = frames.len();
        Ok(Batch {
            frames: Tensor::from_vec(pixels, (n, IMAGE_SIZE, IMAGE_SIZE, 3), device)?
                .to_dtype(DType::F32)?,
            ids,
            text_len,
            rows: Tensor::new(rows, device)?,
            targets: Tensor::new(targets, device)?,
        })
    }
}

/// Which frames train and which evaluate: whole episodes held out, drawn from the seed.
pub(super) struct Split {
    pub train_frames: Vec<usize>,
    pub eval_episodes: Vec<usize>,
    /// At most [`MAX_EVAL_FRAMES`] of the held-out frames, evenly spread.
    pub eval_frames: Vec<usize>,
}

impl Split {
    pub(super) fn new(dataset: &Dataset, holdout: f64, seed: u64) -> Self {
        let episodes = dataset.episodes.len();
        let held = ((episodes as f64 * holdout).round() as usize).min(episodes.saturating_sub(1));
        let mut eval_episodes = permutation(episodes, seed)[..held].to_vec();
        eval_episodes.sort();
        let is_eval = |i: &usize| {
            eval_episodes
                .binary_search(&(dataset.episode_of[*i] as usize))
                .is_ok()
        };
        let train_frames: Vec<usize> = (0..dataset.len()).filter(|i| !is_eval(i)).collect();
        let all_eval: Vec<usize> = (0..dataset.len()).filter(is_eval).collect();
        let stride = all_eval.len().div_ceil(MAX_EVAL_FRAMES).max(1);
        let eval_frames = all_eval.iter().copied().step_by(stride).collect();
        Self {
            train_frames,
            eval_episodes,
            eval_frames,
        }
    }
}

/// One order of the training frames per epoch, from the seed: resuming replays it.
pub(super) struct EpochOrder {
    seed: u64,
    current: Option<(usize, Vec<usize>)>,
}

impl EpochOrder {
    pub(super) fn new(seed: u64) -> Self {
        Self {
            seed,
            current: None,
        }
    }

    /// The training frame at sample position `pos` (step x batch + j).
    pub(super) fn frame(&mut self, frames: &[usize], pos: usize) -> usize {
        let epoch = pos / frames.len();
        if self.current.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let salt = (epoch as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            self.current = Some((epoch, permutation(frames.len(), self.seed ^ salt)));
        }
        let perm = self.current.as_ref().map_or(&[][..], |(_, p)| p.as_slice());
        frames[perm[pos % frames.len()]]
    }
}
