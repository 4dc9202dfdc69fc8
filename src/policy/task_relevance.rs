//! Stage 2: task-relevant patches, from the previous step's text-to-patch attention.

use anyhow::{bail, Result};

use crate::model::llama::LayerAttention;

/// Mean over text query rows of head-mean attention to each patch column.
/// `patch_start` is the position of the first patch of the image; `text` the prompt's rows.
pub fn relevance_scores(
    attention: &LayerAttention,
    patch_start: usize,
    num_patches: usize,
    text: std::ops::Range<usize>,
) -> Result<Vec<f32>> {
    let probs = attention.probs.to_vec2::<f32>()?;
    let text_rows: Vec<&Vec<f32>> = attention
        .positions
        .iter()
        .zip(&probs)
        .filter(|(&p, _)| text.contains(&(p as usize)))
        .map(|(_, row)| row)
        .collect();
    if text_rows.is_empty() {
        bail!("no text query rows in the attention map");
    }
    let mut scores = vec![0f32; num_patches];
    for row in &text_rows {
        for (s, &a) in scores
            .iter_mut()
            .zip(&row[patch_start..patch_start + num_patches])
        {
            *s += a;
        }
    }
    let n = text_rows.len() as f32;
    scores.iter_mut().for_each(|s| *s /= n);
    Ok(scores)
}

/// The `k` most attended patches (ties by index).
pub fn task_relevant_patches(scores: &[f32], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    order.truncate(k);
    order
}
