"""A Llama-2-layout BPE tokenizer trained on instruction-like text, and the prompt's ids.
"""

from __future__ import annotations

import json

from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

from fixture_spec import INSTRUCTION, PAD_ID, SPACE

def tokenizer_corpus() -> list[str]:
    verbs = ["pick up", "place", "put", "move", "push", "pull", "open", "close", "lift", "grab", "stack",
             "wipe", "turn", "slide", "rotate", "drop", "fold", "pour", "flip", "knock over", "sweep",
             "insert", "remove", "take"]
    colors = ["red", "blue", "green", "yellow", "orange", "purple", "white", "black", "pink", "brown", "silver"]
    nouns = ["block", "cup", "sponge", "bowl", "drawer", "towel", "spoon", "pot", "carrot", "lid", "cloth",
             "bottle", "can", "banana", "marker", "knife", "fork", "plate", "box", "eggplant", "mushroom", "pan",
             "kettle", "cube"]
    places = ["in the bowl", "on the plate", "in the sink", "on the table", "to the left", "to the right",
              "into the drawer", "on top of the block", "next to the pot", "behind the box",
              "in front of the robot", "under the shelf", "near the stove", "onto the tray", "inside the basket",
              "beside the microwave"]
    corpus = []
    for vi, v in enumerate(verbs):
        for ni, n in enumerate(nouns):
            c = colors[(vi * 7 + ni * 3) % len(colors)]
            p = places[(vi * 5 + ni) % len(places)]
            corpus.append(f"In: What action should the robot take to {v} the {c} {n} and place it {p}?")
    corpus += ["Out: the robot moves the gripper slowly", "What should the robot do next?", INSTRUCTION]
    return corpus


def make_tokenizer() -> Tokenizer:
    """Llama-2-style BPE: <unk>=0 <s>=1 </s>=2, byte tokens <0x00>..<0xFF> = 3..258, learned pieces
    259..511, <PAD>=512 (added special token).  Normalizer Prepend("▁") + Replace(" ", "▁"), no
    pre-tokenizer, byte_fallback, fuse_unk, TemplateProcessing "<s> $A"."""
    # 1) learn merges on words (Metaspace split, so no merge ever crosses a word boundary)
    tr = Tokenizer(models.BPE(unk_token="<unk>"))
    tr.pre_tokenizer = pre_tokenizers.Metaspace(replacement=SPACE, prepend_scheme="always", split=True)
    trainer = trainers.BpeTrainer(vocab_size=512 - 256, special_tokens=["<unk>", "<s>", "</s>"],
                                  show_progress=False)
    tr.train_from_iterator(tokenizer_corpus(), trainer=trainer)
    trained = json.loads(tr.to_str())["model"]
    pieces = sorted(trained["vocab"].items(), key=lambda kv: kv[1])
    assert [p for p, _ in pieces[:3]] == ["<unk>", "<s>", "</s>"]
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for byte in range(256):
        vocab[f"<0x{byte:02X}>"] = 3 + byte
    for piece, _ in pieces[3:]:
        assert piece not in vocab
        vocab[piece] = len(vocab)
    assert len(vocab) == 512, len(vocab)
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in trained["merges"]]
    # 2) the final Llama-2-layout tokenizer
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>", fuse_unk=True, byte_fallback=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend(SPACE), normalizers.Replace(" ", SPACE)])
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence([decoders.Replace(SPACE, " "), decoders.ByteFallback(), decoders.Fuse(),
                                     decoders.Strip(" ", 1, 0)])
    tok.add_special_tokens([AddedToken(t, normalized=False, special=True) for t in ["<unk>", "<s>", "</s>"]])
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", pair="<s> $A <s>:1 $B:1",
                                                       special_tokens=[("<s>", 1)])
    tok.add_special_tokens([AddedToken("<PAD>", normalized=False, special=True)])
    assert tok.token_to_id("<PAD>") == PAD_ID and tok.get_vocab_size() == 513
    assert tok.token_to_id(SPACE) is not None
    return tok


def prompt_ids(tok: Tokenizer) -> tuple[list[int], int]:
    prompt = f"In: What action should the robot take to {INSTRUCTION.lower()}?\nOut:"
    ids = tok.encode(prompt).ids
    assert ids[0] == 1 and ids.count(1) == 1
    space_id = tok.token_to_id(SPACE)
    if ids[-1] != space_id:
        ids = ids + [space_id]
    assert tok.decode(ids[:-1]) == prompt
    return ids, space_id
