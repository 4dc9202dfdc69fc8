"""The trainer's dataset format (what `gvla train --dataset DIR` reads, src/train/data.rs):

- `demos.safetensors`: `images` u8 [N, 224, 224, 3], `actions` f32 [N, 7] (raw, the policy's
  convention), `episode` u32 [N] (the episode index of each frame), and `proprio` f32 [N, 8]
  when every demo has it (OFT's eef position, axis-angle, gripper joints);
- `episodes.json`: one entry per episode (`suite`, `seed`, `instruction`, `start`, `len`,
  `success`; extra keys are ignored by the loader);
- `dataset_statistics.json`: OpenVLA's action statistics (q01, q99, mean, std, min, max, mask;
  the gripper is not normalized) under OpenVLA's key for the suite (`libero_spatial_no_noops`):
  `gvla train` trains on the file's only key and gives the checkpoint's norm_stats that name.

Frames are resized from the bridge's 256x256 to the towers' 224 with PIL's bicubic resize, the
node's default `image_pipeline` (hf_processor), which the node reproduces to the bit: the
policy then sees at evaluation exactly what it was trained on.
"""

import json
import os

import numpy as np

IMAGE_SIZE = 224  # OPENVLA_IMAGE_SIZE: the trainer refuses any other
ACTION_DIM = 7


def resize_frame(frame, size=IMAGE_SIZE):
    """256x256 RGB -> size x size as the node's hf_processor pipeline does (PIL bicubic)."""
    from PIL import Image
    if frame.shape[:2] == (size, size):
        return frame
    return np.asarray(Image.fromarray(frame).resize((size, size), Image.BICUBIC))


def statistics(actions, trajectories):
    """OpenVLA's `dataset_statistics.json` entry (numpy's linear quantiles, population std;
    the gripper, the 7th column, not normalized)."""
    a = np.asarray(actions, np.float64)
    return {
        "action": {
            "q01": np.quantile(a, 0.01, axis=0).tolist(),
            "q99": np.quantile(a, 0.99, axis=0).tolist(),
            "mean": a.mean(axis=0).tolist(),
            "std": a.std(axis=0).tolist(),
            "min": a.min(axis=0).tolist(),
            "max": a.max(axis=0).tolist(),
            "mask": [True] * (a.shape[1] - 1) + [False],
        },
        "num_transitions": int(len(a)),
        "num_trajectories": int(trajectories),
    }


class SafetensorsWriter:
    """Streams `images` into a safetensors file whose frame count is known up front (the
    merge adds up the shards first), so a dataset of many GB never sits in memory."""

    def __init__(self, path, frames, size=IMAGE_SIZE, proprio_dim=0):
        self.path, self.frames, self.size = path, frames, size
        image_bytes = frames * size * size * 3
        action_bytes = frames * ACTION_DIM * 4
        end = image_bytes + action_bytes + frames * 4
        header = {
            "images": {"dtype": "U8", "shape": [frames, size, size, 3],
                       "data_offsets": [0, image_bytes]},
            "actions": {"dtype": "F32", "shape": [frames, ACTION_DIM],
                        "data_offsets": [image_bytes, image_bytes + action_bytes]},
            "episode": {"dtype": "U32", "shape": [frames],
                        "data_offsets": [image_bytes + action_bytes,
                                         image_bytes + action_bytes + frames * 4]},
        }
        self.proprio_dim = proprio_dim
        if proprio_dim:
            header["proprio"] = {"dtype": "F32", "shape": [frames, proprio_dim],
                                 "data_offsets": [end, end + frames * proprio_dim * 4]}
        text = json.dumps(header).encode()
        text += b" " * (-len(text) % 8)  # data starts 8-byte aligned
        self.tmp = path + ".partial"
        self.f = open(self.tmp, "wb")
        self.f.write(len(text).to_bytes(8, "little"))
        self.f.write(text)
        self.written = 0
        self.actions, self.episode, self.proprio = [], [], []

    def add(self, frames, actions, episode, proprio=None):
        frames = np.ascontiguousarray(frames, np.uint8)
        assert frames.shape[1:] == (self.size, self.size, 3), frames.shape
        assert len(frames) == len(actions)
        self.f.write(frames.tobytes())
        self.written += len(frames)
        self.actions.append(np.asarray(actions, "<f4").reshape(-1, ACTION_DIM))
        self.episode.append(np.full(len(frames), episode, "<u4"))
        if self.proprio_dim:
            self.proprio.append(np.asarray(proprio, "<f4").reshape(len(frames), self.proprio_dim))

    def close(self):
        if self.written != self.frames:
            raise ValueError(f"{self.written} frames written, {self.frames} announced")
        self.f.write(np.concatenate(self.actions).tobytes())
        self.f.write(np.concatenate(self.episode).tobytes())
        if self.proprio_dim:
            self.f.write(np.concatenate(self.proprio).tobytes())
        self.f.close()
        os.replace(self.tmp, self.path)
        proprio = np.concatenate(self.proprio) if self.proprio_dim else None
        return np.concatenate(self.actions), proprio


def write_metadata(out, episodes, actions, key, stats_from=None, proprio=None):
    """`episodes.json` and `dataset_statistics.json` (the stats under `key`, OpenVLA's dataset
    name, e.g. `libero_spatial_no_noops`: the trained checkpoint's `unnorm_key`): the actions'
    computed, or those under `key` in `stats_from` (a `dataset_statistics.json`, or a
    checkpoint's `config.json`, whose `norm_stats` they are) as they are; the proprio's (OFT's `proprio`
    entry, every dimension normalized) computed when there is proprio."""
    with open(os.path.join(out, "episodes.json"), "w") as f:
        json.dump(episodes, f, indent=1)
    if stats_from:
        with open(stats_from) as f:
            given = json.load(f)
        # A checkpoint's config.json carries them as norm_stats.
        stats = {"action": given.get("norm_stats", given)[key]["action"]}
        stats["num_transitions"], stats["num_trajectories"] = int(len(actions)), len(episodes)
    else:
        stats = statistics(actions, len(episodes))
    if proprio is not None:
        entry = statistics(proprio, len(episodes))["action"]
        entry["mask"] = [True] * proprio.shape[1]
        stats["proprio"] = entry
    with open(os.path.join(out, "dataset_statistics.json"), "w") as f:
        json.dump({key: stats}, f, indent=2)
    return stats


def read_safetensors(path):
    """A safetensors file as {name: numpy array} (memory-mapped; for checks and tests)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
    base = 8 + n
    mm = np.memmap(path, np.uint8, "r")
    dtypes = {"U8": np.uint8, "F32": "<f4", "U32": "<u4"}
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = mm[base + a:base + b].view(dtypes[t["dtype"]]).reshape(t["shape"])
    return out
