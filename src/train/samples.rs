//! Which frames train and which are held out, the order an epoch visits them, and their
//! prompts and target tokens as batches.

use std::borrow::Cow;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};

use super::data::{action_tokens, Dataset, ACTION_DIM, IMAGE_SIZE};
use super::net::{Batch, ParallelInputs};
use super::{permutation, BINS, MAX_EVAL_FRAMES};
use crate::model::oft::{PLACEHOLDER_TOKEN_ID, STOP_TOKEN_ID};
use crate::model::{OpenVlaConfig, PromptTokenizer};
use crate::preprocess::shifted_crop;

/// What a sample's sequence holds after its patches and prompt: OpenVLA's action tokens,
/// predicted one after the other, or OFT's chunk, decoded in parallel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionLayout {
    /// The 7 action tokens as inputs (teacher forcing), causal attention.
    Autoregressive,
    /// OFT: a proprio row after the patches (when `proprio`), `chunk` x 7 zeroed placeholders
    /// and the stop token, bidirectional attention; each placeholder's row before it predicts
    /// its token, the actions of this frame and the next `chunk - 1` of its episode.
    Parallel { chunk: usize, proprio: bool },
}

impl ActionLayout {
    fn chunk(self) -> usize {
        match self {
            Self::Autoregressive => 1,
            Self::Parallel { chunk, .. } => chunk,
        }
    }
}

/// The frames a run trains and evaluates on, with their token sequences.
pub(super) struct Samples<'a> {
    dataset: &'a Dataset,
    /// Per episode: the prompt ids, starting with BOS and ending with "▁".
    prompts: Vec<Vec<u32>>,
    /// Per frame: its 7 target action tokens.
    tokens: Vec<Vec<u32>>,
    patches: usize,
    layout: ActionLayout,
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
        layout: ActionLayout,
        crop_area: Option<f32>,
    ) -> Result<Self> {
        if matches!(layout, ActionLayout::Parallel { proprio: true, .. })
            && dataset.proprio.is_none()
        {
            bail!("training with proprio, but the dataset has no proprio");
        }
        Ok(Self {
            dataset,
            prompts: dataset
                .episodes
                .iter()
                .map(|e| tokenizer.encode(&e.instruction))
                .collect::<Result<Vec<_>>>()?,
            tokens: dataset
                .actions
                .iter()
                .map(|a| action_tokens(a, &dataset.stats, base_vocab, BINS))
                .collect(),
            patches: config.vision_towers()?[0].num_patches(),
            layout,
            crop_area,
        })
    }

    /// Frame `i`'s target tokens: its action's, and in a chunk the next ones of its episode
    /// (its last action repeated past the end).
    fn targets(&self, i: usize) -> impl Iterator<Item = u32> + '_ {
        let last = self.dataset.episode_last(i);
        (0..self.layout.chunk()).flat_map(move |k| self.tokens[(i + k).min(last)].iter().copied())
    }

    /// The text after the patches (and proprio row): the prompt, then the action inputs.
    fn text(&self, i: usize) -> Vec<u32> {
        let prompt = &self.prompts[self.dataset.episode_of[i] as usize];
        match self.layout {
            // The last action token is only predicted, never an input.
            ActionLayout::Autoregressive => {
                let inputs = &self.tokens[i][..ACTION_DIM - 1];
                prompt.iter().chain(inputs).copied().collect()
            }
            ActionLayout::Parallel { chunk, .. } => {
                let placeholders = std::iter::repeat_n(PLACEHOLDER_TOKEN_ID, chunk * ACTION_DIM);
                let text = prompt.iter().copied().chain(placeholders);
                text.chain([STOP_TOKEN_ID]).collect()
            }
        }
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
        let text: Vec<Vec<u32>> = frames.iter().map(|&i| self.text(i)).collect();
        let text_len = text.iter().map(Vec::len).max().unwrap_or(0);
        let (parallel, proprio) = match self.layout {
            ActionLayout::Autoregressive => (false, false),
            ActionLayout::Parallel { proprio, .. } => (true, proprio),
        };
        let extra = usize::from(proprio);
        let seq = self.patches + extra + text_len;
        let actions = self.layout.chunk() * ACTION_DIM;
        let n = frames.len();
        let mut ids = Vec::with_capacity(n * text_len);
        let (mut rows, mut targets) = (Vec::new(), Vec::new());
        let (mut kept, mut padding, mut states) = (Vec::new(), Vec::new(), Vec::new());
        let mut pixels = Vec::with_capacity(n * IMAGE_SIZE * IMAGE_SIZE * 3);
        for (b, (&i, t)) in frames.iter().zip(&text).enumerate() {
            let shift = match crops {
                Crops::Centre => (0.5, 0.5),
                Crops::Shifted(shifts) => shifts[b],
            };
            ids.extend(t.iter().copied().chain(std::iter::repeat(0)).take(text_len));
            let prompt_len = self.prompts[self.dataset.episode_of[i] as usize].len();
            // Text id k >= 1 sits at position patches + extra + k: the last prompt row
            // predicts the first action token, each row the next one.
            let first = b * seq + self.patches + extra + prompt_len - 1;
            rows.extend((0..actions).map(|j| (first + j) as u32));
            targets.extend(self.targets(i));
            pixels.extend_from_slice(&self.pixels(i, shift)?);
            if parallel {
                // OFT zeroes its placeholders' embeddings and attends over the real rows only.
                kept.extend((0..text_len).map(|k| f32::from(k < prompt_len || k == t.len() - 1)));
                let real = self.patches + extra + t.len();
                padding.extend((0..seq).map(|k| if k < real { 0.0 } else { f32::NEG_INFINITY }));
            }
            if proprio {
                let p = self.dataset.proprio.as_ref().context("no proprio")?;
                states.extend(p.normalized(i));
            }
        }
        Ok(Batch {
            frames: Tensor::from_vec(pixels, (n, IMAGE_SIZE, IMAGE_SIZE, 3), device)?
                .to_dtype(DType::F32)?,
            ids,
            text_len,
            rows: Tensor::new(rows, device)?,
            targets: Tensor::new(targets, device)?,
            parallel: parallel
                .then(|| -> Result<ParallelInputs> {
                    Ok(ParallelInputs {
                        kept: Tensor::from_vec(kept, (n, text_len, 1), device)?,
                        key_padding: Tensor::from_vec(padding, (n, 1, 1, seq), device)?,
                    })
                })
                .transpose()?,
            proprio: proprio
                .then(|| {
                    let dim = states.len() / n;
                    Tensor::from_vec(states, (n, dim), device)
                })
                .transpose()?,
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
