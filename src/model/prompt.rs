//! OpenVLA's prompt, tokenized with the checkpoint's own `tokenizer.json`.

use std::path::Path;

use anyhow::{anyhow, bail, Result};
use tokenizers::Tokenizer;

pub const BOS_ID: u32 = 1;
/// The bare "▁" piece that OpenVLA appends (id 29871 in Llama-2's vocabulary).
const SPACE_PIECE: &str = "\u{2581}";

pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    space_id: u32,
}

impl PromptTokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        let tokenizer = Tokenizer::from_file(path)
            .map_err(|e| anyhow!("cannot load tokenizer {}: {e}", path.display()))?;
        let Some(space_id) = tokenizer.token_to_id(SPACE_PIECE) else {
            bail!("{}: the vocabulary has no bare \"▁\" token", path.display());
        };
        Ok(Self {
            tokenizer,
            space_id,
        })
    }

    pub fn space_id(&self) -> u32 {
        self.space_id
    }

    /// `[BOS] + prompt ids (+ "▁" unless already last)`; BOS stands first exactly once.
    pub fn encode(&self, instruction: &str) -> Result<Vec<u32>> {
        let prompt = format!(
            "In: What action should the robot take to {}?\nOut:",
            instruction.to_lowercase()
        );
        let encoding = self
            .tokenizer
            .encode(prompt, true)
            .map_err(|e| anyhow!("cannot tokenize the prompt: {e}"))?;
        let mut ids: Vec<u32> = vec![BOS_ID];
        ids.extend(
            encoding
                .get_ids()
                .iter()
                .copied()
                .skip_while(|&id| id == BOS_ID),
        );
        if ids.last() != Some(&self.space_id) {
            ids.push(self.space_id);
        }
        Ok(ids)
    }
}
