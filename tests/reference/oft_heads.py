"""OFT's proprio projector and L1-regression action head (as moojink/openvla-oft defines them), an
independent forward of the head and their random init.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from oft_spec import ACTION_DIM, CHUNK, HIDDEN, PROPRIO_DIM

class ProprioProjector(nn.Module):
    """prismatic/models/projectors.py"""

    def __init__(self, llm_dim: int, proprio_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim, bias=True)
        self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)
        self.act_fn1 = nn.GELU()

    def forward(self, x):
        return self.fc2(self.act_fn1(self.fc1(x)))


class MLPResNetBlock(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for b in self.mlp_resnet_blocks:
            x = b(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """prismatic/models/action_heads.py (input_dim = hidden_dim = llm_dim)."""

    def __init__(self, input_dim, hidden_dim, action_dim):
        super().__init__()
        self.model = MLPResNet(num_blocks=2, input_dim=input_dim * ACTION_DIM, hidden_dim=hidden_dim,
                               output_dim=action_dim)

    def predict_action(self, h):  # h: (B, CHUNK*ACTION_DIM, D)
        return self.model(h.reshape(h.shape[0], CHUNK, -1))


def manual_head(sd: dict[str, torch.Tensor], h: torch.Tensor) -> torch.Tensor:
    """Independent L1 head from the state dict: (56, D) -> (CHUNK, ACTION_DIM)."""
    x = h.reshape(CHUNK, -1)
    x = F.layer_norm(x, (x.shape[-1],), sd["model.layer_norm1.weight"], sd["model.layer_norm1.bias"], 1e-5)
    x = torch.relu(x @ sd["model.fc1.weight"].T + sd["model.fc1.bias"])
    for b in range(2):
        p = f"model.mlp_resnet_blocks.{b}.ffn."
        y = F.layer_norm(x, (x.shape[-1],), sd[p + "0.weight"], sd[p + "0.bias"], 1e-5)
        x = x + torch.relu(y @ sd[p + "1.weight"].T + sd[p + "1.bias"])
    x = F.layer_norm(x, (x.shape[-1],), sd["model.layer_norm2.weight"], sd["model.layer_norm2.bias"], 1e-5)
    return x @ sd["model.fc2.weight"].T + sd["model.fc2.bias"]


def random_heads(seed: int, kn: dict) -> tuple[ProprioProjector, L1RegressionActionHead]:
    g = torch.Generator().manual_seed(seed * 7919 + 13)
    torch.manual_seed(seed + 1)

    def randn(*s):
        return torch.randn(s, generator=g, dtype=torch.float32)

    pp = ProprioProjector(HIDDEN, PROPRIO_DIM).eval()
    ah = L1RegressionActionHead(HIDDEN, HIDDEN, ACTION_DIM).eval()
    with torch.no_grad():
        pp.fc1.weight.copy_(randn(HIDDEN, PROPRIO_DIM) * kn["pp_fc1"] / math.sqrt(PROPRIO_DIM))
        pp.fc1.bias.copy_(0.1 * randn(HIDDEN))
        pp.fc2.weight.copy_(randn(HIDDEN, HIDDEN) * kn["pp_fc2"] / math.sqrt(HIDDEN))
        pp.fc2.bias.copy_(0.05 * randn(HIDDEN))
        for name, p in sorted(ah.named_parameters()):
            if name.endswith("weight") and p.ndim == 1:  # LayerNorm
                p.copy_(1.0 + 0.1 * randn(*p.shape))
            elif name.endswith("bias"):
                p.copy_(0.05 * randn(*p.shape))
            else:
                gain = kn["ah_fc1"] if name == "model.fc1.weight" else kn["ah_block"]
                p.copy_(randn(*p.shape) * gain / math.sqrt(p.shape[1]))
    return pp, ah
