//! Greedy decoding's choice and the margin (Eq. 1 of the gate): top-1 minus top-2 of the
//! softmax over the whole vocabulary, on the host for CPU logits, on the device otherwise.

use candle_core::{Device, Result, Tensor, D};

use crate::kernels::native_device;

/// Greedy tokens and their top-1/top-2 margins, picked where the logits are: on the host for
/// CPU logits (f64 softmax, as the goldens were checked), on the device otherwise, where a
/// decoded token feeds the next pass without a copy to the host; one copy at the end.
pub enum GreedyPicks {
    Host {
        tokens: Vec<u32>,
        margins: Vec<f32>,
    },
    Device {
        tokens: Vec<Tensor>,
        margins: Vec<Tensor>,
    },
}

impl GreedyPicks {
    pub fn new(device: &Device) -> Self {
        if native_device(device) {
            Self::Host {
                tokens: Vec::new(),
                margins: Vec::new(),
            }
        } else {
            Self::Device {
                tokens: Vec::new(),
                margins: Vec::new(),
            }
        }
    }

    /// Picks each row of `[rows, vocab]` f32 logits; the picked ids `[rows]` (u32), on the
    /// logits' device.
    pub fn push(&mut self, logits: &Tensor) -> Result<Tensor> {
        match self {
            Self::Host { tokens, margins } => {
                let rows = logits.to_vec2::<f32>()?;
                let picked: Vec<u32> = rows.iter().map(|r| argmax(r)).collect();
                margins.extend(rows.iter().map(|r| top2_margin(r)));
                tokens.extend(&picked);
                Tensor::new(picked, logits.device())
            }
            Self::Device { tokens, margins } => {
                let (ids, margin) = greedy_on_device(logits)?;
                tokens.push(ids.clone());
                margins.push(margin);
                Ok(ids)
            }
        }
    }

    /// Every pick so far, in order: `(tokens, margins)`.
    pub fn finish(self) -> Result<(Vec<u32>, Vec<f32>)> {
        match self {
            Self::Host { tokens, margins } => Ok((tokens, margins)),
            Self::Device { tokens, .. } if tokens.is_empty() => Ok((Vec::new(), Vec::new())),
            Self::Device { tokens, margins } => Ok((
                Tensor::cat(&tokens, 0)?.to_vec1::<u32>()?,
                Tensor::cat(&margins, 0)?.to_vec1::<f32>()?,
            )),
        }
    }
}

/// Greedy ids `[rows]` (u32) and top-1 minus top-2 probabilities `[rows]` (f32) of `[rows,
/// vocab]` f32 logits, in candle's ops (on any device).
pub fn greedy_on_device(logits: &Tensor) -> Result<(Tensor, Tensor)> {
    let probs = candle_nn::ops::softmax_last_dim(logits)?;
    let ids = probs.argmax_keepdim(D::Minus1)?;
    let top1 = probs.max_keepdim(D::Minus1)?;
    let vocab = logits.dim(D::Minus1)? as u32;
    let columns = Tensor::arange(0u32, vocab, logits.device())?.unsqueeze(0)?;
    // The runner-up: the largest probability once the top one's column is zeroed (a tie
    // leaves its twin, margin 0, as on the host).
    let others = columns
        .broadcast_eq(&ids)?
        .where_cond(&probs.zeros_like()?, &probs)?;
    let top2 = others.max_keepdim(D::Minus1)?;
    Ok((ids.squeeze(1)?, (top1 - top2)?.squeeze(1)?))
}

/// Softmax over the whole vocabulary: top-1 minus top-2 probability of one logits row.
pub fn top2_margin(logits: &[f32]) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let (mut p1, mut p2, mut sum) = (0f64, 0f64, 0f64);
    for &x in logits {
        let e = ((x - max) as f64).exp();
        sum += e;
        if e > p1 {
            p2 = p1;
            p1 = e;
        } else if e > p2 {
            p2 = e;
        }
    }
    ((p1 - p2) / sum) as f32
}

/// Greedy choice over all logits (first index on ties, as torch.argmax).
pub fn argmax(logits: &[f32]) -> u32 {
    let mut best = 0;
    for (i, &x) in logits.iter().enumerate() {
        if x > logits[best] {
            best = i;
        }
    }
    best as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_picks_match_the_host_picks() {
        let dev = Device::Cpu;
        let logits = (Tensor::randn(0f32, 4., (5, 700), &dev).unwrap())
            .contiguous()
            .unwrap();
        let (ids, margins) = greedy_on_device(&logits).unwrap();
        let (ids, margins) = (
            ids.to_vec1::<u32>().unwrap(),
            margins.to_vec1::<f32>().unwrap(),
        );
        for (row, values) in logits.to_vec2::<f32>().unwrap().iter().enumerate() {
            assert_eq!(ids[row], argmax(values));
            assert!((margins[row] - top2_margin(values)).abs() < 1e-5);
        }
    }

    #[test]
    fn a_tie_has_a_zero_margin_on_the_device_as_on_the_host() {
        let row = [0.5f32, 3.0, -1.0, 3.0];
        let logits = Tensor::new(&[row], &Device::Cpu).unwrap();
        let (ids, margins) = greedy_on_device(&logits).unwrap();
        assert_eq!(top2_margin(&row), 0.0);
        assert_eq!(margins.to_vec1::<f32>().unwrap(), [0.0]);
        assert!([1, 3].contains(&ids.to_vec1::<u32>().unwrap()[0]));
    }
}
