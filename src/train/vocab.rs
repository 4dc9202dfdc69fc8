//! A Llama-style BPE `tokenizer.json` whose words are those of the dataset's instructions.
//!
//! Every word of the prompt becomes one piece (`▁pick`), reached by merges that extend a
//! `▁`-prefix one character at a time, so the merges never compete; any other text falls back
//! to characters and bytes. The action bins take the last 256 ids, as in OpenVLA.

use std::collections::BTreeSet;

use anyhow::{anyhow, Result};
use serde_json::{json, Map, Value};
use tokenizers::Tokenizer;

const SPACE: char = '\u{2581}';
const TEMPLATE: &str = "In: What action should the robot take to ?\nOut:";
const SPECIAL: [&str; 3] = ["<unk>", "<s>", "</s>"];

/// The words of a text that become pieces: each space-separated run's alphanumeric start.
fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(' ')
        .map(|w| {
            w.chars()
                .take_while(|c| c.is_alphanumeric())
                .collect::<String>()
        })
        .filter(|w| !w.is_empty())
}

/// The first word of the instructions that a tokenizer built here has no piece for.
pub fn missing_word<'a>(
    tokenizer: &std::path::Path,
    instructions: impl Iterator<Item = &'a str>,
) -> Result<Option<String>> {
    let tokenizer = Tokenizer::from_file(tokenizer)
        .map_err(|e| anyhow!("cannot load tokenizer {}: {e}", tokenizer.display()))?;
    Ok(instructions
        .flat_map(|i| words(&i.to_lowercase()).collect::<Vec<_>>())
        .find(|w| tokenizer.token_to_id(&format!("{SPACE}{w}")).is_none()))
}

/// The tokenizer JSON (as the `tokenizers` crate writes it) and V, the vocabulary without padding.
pub struct BuiltTokenizer {
    pub json: String,
    pub base_vocab: usize,
}

/// Vocabulary from the instructions (lowercased, as the prompt is) and the prompt template;
/// V is padded so that V and V + 64 are multiples of 64 (OpenVLA pads 32000 to 32064).
pub fn build_tokenizer<'a>(
    instructions: impl Iterator<Item = &'a str>,
    bins: usize,
) -> Result<BuiltTokenizer> {
    let texts: Vec<String> = std::iter::once(TEMPLATE.to_string())
        .chain(instructions.map(str::to_lowercase))
        .collect();
    let mut pieces: Vec<String> = SPECIAL.iter().map(|s| s.to_string()).collect();
    pieces.extend((0..=255u8).map(|b| format!("<0x{b:02X}>")));
    let chars: BTreeSet<char> = texts
        .iter()
        .flat_map(|t| t.chars())
        .filter(|c| *c != ' ')
        .collect();
    pieces.push(SPACE.to_string());
    pieces.extend(chars.iter().map(char::to_string));
    let words: BTreeSet<String> = texts.iter().flat_map(|t| words(t)).collect();
    let mut merges: Vec<(String, String)> = Vec::new();
    let mut known: BTreeSet<String> = pieces.iter().cloned().collect();
    for word in &words {
        let mut prefix = SPACE.to_string();
        for c in word.chars() {
            let next = format!("{prefix}{c}");
            if known.insert(next.clone()) {
                merges.push((prefix.clone(), c.to_string()));
                pieces.push(next.clone());
            }
            prefix = next;
        }
    }
    let unused = (64 - (pieces.len() + bins) % 64) % 64;
    pieces.extend((0..unused).map(|i| format!("<unused_{i}>")));
    pieces.extend((0..bins).map(|i| format!("<action_{i}>")));
    let base_vocab = pieces.len();
    let vocab: Map<String, Value> = pieces
        .iter()
        .enumerate()
        .map(|(i, p)| (p.clone(), json!(i)))
        .collect();
    let added: Vec<Value> = SPECIAL
        .iter()
        .enumerate()
        .map(|(id, content)| {
            json!({"id": id, "content": content, "single_word": false, "lstrip": false,
                   "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    let spec = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "Prepend", "prepend": SPACE.to_string()},
            {"type": "Replace", "pattern": {"String": " "}, "content": SPACE.to_string()}]},
        "pre_tokenizer": null,
        "post_processor": {"type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                     {"SpecialToken": {"id": "<s>", "type_id": 1}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<s>": {"id": "<s>", "ids": [1], "tokens": ["<s>"]}}},
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": SPACE.to_string()}, "content": " "},
            {"type": "ByteFallback"}, {"type": "Fuse"},
            {"type": "Strip", "content": " ", "start": 1, "stop": 0}]},
        "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>",
                  "continuing_subword_prefix": null, "end_of_word_suffix": null, "fuse_unk": true,
                  "byte_fallback": true, "ignore_merges": false, "vocab": vocab, "merges": merges},
    });
    let tokenizer: Tokenizer = spec
        .to_string()
        .parse()
        .map_err(|e| anyhow!("the generated tokenizer does not load: {e}"))?;
    let json = tokenizer
        .to_string(true)
        .map_err(|e| anyhow!("cannot serialize the tokenizer: {e}"))?;
    Ok(BuiltTokenizer { json, base_vocab })
}
