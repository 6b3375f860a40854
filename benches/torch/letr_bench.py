#!/usr/bin/env python3
"""PyTorch copy of the linedet3d network presets, timed for `cargo xtask bench-torch`.

The network is the stage-1 (coarse) LeTR model of `crates/linedet3d` written with PyTorch
modules: torchvision-style ResNet with frozen batch norm (BasicBlock for the CPU preset,
Bottleneck for the paper preset), 1x1 input projection, DETR sine position encoding, DETR
post-norm transformer (queries start at zero, query embedding as positional input), class head
(2 logits) and a 3-layer line MLP (6 values) on every decoder layer. The training step is the
one of the Rust side: Hungarian-matched cross-entropy (eos_coef 0.1) + 5 x L1 on the last and
every auxiliary decoder layer, backward, gradient clipping to norm 0.1, AdamW.

Protocol (one process per thread setting, driven by the xtask):
    letr_bench.py --threads N
reads lines `CASE ITERS` on stdin, with CASE one of
    train-cpu-b16, train-cpu-b8, infer-cpu-b1, infer-paper-b1, train-paper-b1
and answers each with one JSON line {"case": ..., "ms": [per-iteration wall ms]} after one
untimed warm-up iteration. Models and inputs are built on first use of a case.
"""

import argparse
import itertools
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters (DETR's FrozenBatchNorm2d)."""

    def __init__(self, n):
        super().__init__()
        self.register_buffer("weight", torch.ones(n))
        self.register_buffer("bias", torch.zeros(n))
        self.register_buffer("running_mean", torch.zeros(n))
        self.register_buffer("running_var", torch.ones(n))

    def forward(self, x):
        scale = self.weight * (self.running_var + 1e-5).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale.reshape(1, -1, 1, 1) + shift.reshape(1, -1, 1, 1)


def conv(cin, cout, k, stride=1):
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, width, stride):
        super().__init__()
        cout = width
        self.conv1, self.bn1 = conv(cin, width, 3, stride), FrozenBatchNorm2d(width)
        self.conv2, self.bn2 = conv(width, width, 3), FrozenBatchNorm2d(width)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(conv(cin, cout, 1, stride), FrozenBatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, width, stride):
        super().__init__()
        cout = width * 4
        self.conv1, self.bn1 = conv(cin, width, 1), FrozenBatchNorm2d(width)
        self.conv2, self.bn2 = conv(width, width, 3, stride), FrozenBatchNorm2d(width)
        self.conv3, self.bn3 = conv(width, cout, 1), FrozenBatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(conv(cin, cout, 1, stride), FrozenBatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        return F.relu(self.bn3(self.conv3(y)) + idt)


class Backbone(nn.Module):
    """ResNet body returning the map of every kept stage; stages before `train_from` frozen."""

    def __init__(self, block, layers, width, num_stages, train_from):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = FrozenBatchNorm2d(width)
        stages, cin = [], width
        for i in range(num_stages):
            w = width * 2**i
            blocks = []
            for j in range(layers[i]):
                stride = 2 if (j == 0 and i > 0) else 1
                blocks.append(block(cin, w, stride))
                cin = w * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.channels = [width * 2**i * block.expansion for i in range(num_stages)]
        if train_from >= 1:
            self.conv1.weight.requires_grad_(False)
        for i, s in enumerate(self.stages):
            if i + 1 < train_from:
                for p in s.parameters():
                    p.requires_grad_(False)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        out = []
        for s in self.stages:
            x = s(x)
            out.append(x)
        return out


def sine_position(b, h, w, d):
    """DETR PositionEmbeddingSine(normalize=True) without padding: [B, d, H, W]."""
    f = d // 2
    y = torch.arange(1, h + 1, dtype=torch.float32).reshape(1, h, 1).expand(b, h, w)
    x = torch.arange(1, w + 1, dtype=torch.float32).reshape(1, 1, w).expand(b, h, w)
    eps, scale = 1e-6, 2 * math.pi
    y = y / (h + eps) * scale
    x = x / (w + eps) * scale
    dim_t = torch.arange(f, dtype=torch.float32)
    dim_t = 10000 ** (2 * (dim_t // 2) / f)
    px, py = x[..., None] / dim_t, y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=4).flatten(3)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=4).flatten(3)
    return torch.cat((py, px), dim=3).permute(0, 3, 1, 2)


class EncoderLayer(nn.Module):
    def __init__(self, d, heads, ffn, p):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=p)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.do, self.do1, self.do2 = nn.Dropout(p), nn.Dropout(p), nn.Dropout(p)

    def forward(self, src, pos):
        q = src + pos
        src = self.norm1(src + self.do1(self.self_attn(q, q, src, need_weights=False)[0]))
        f = self.linear2(self.do(F.relu(self.linear1(src))))
        return self.norm2(src + self.do2(f))


class DecoderLayer(nn.Module):
    def __init__(self, d, heads, ffn, p):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=p)
        self.multihead_attn = nn.MultiheadAttention(d, heads, dropout=p)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.do, self.do1, self.do2, self.do3 = (nn.Dropout(p) for _ in range(4))

    def forward(self, tgt, memory, pos, query_pos):
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.do1(self.self_attn(q, q, tgt, need_weights=False)[0]))
        a = self.multihead_attn(tgt + query_pos, memory + pos, memory, need_weights=False)[0]
        tgt = self.norm2(tgt + self.do2(a))
        f = self.linear2(self.do(F.relu(self.linear1(tgt))))
        return self.norm3(tgt + self.do3(f))


class Letr(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        block = BasicBlock if cfg["block"] == "basic" else Bottleneck
        self.backbone = Backbone(block, cfg["layers"], cfg["width"], cfg["stages"], cfg["train_from"])
        d = cfg["d"]
        self.layer = cfg["layer1_num"]
        self.input_proj = nn.Conv2d(self.backbone.channels[self.layer], d, 1)
        args = (d, cfg["heads"], cfg["ffn"], 0.1)
        self.enc = nn.ModuleList(EncoderLayer(*args) for _ in range(cfg["enc"]))
        self.dec = nn.ModuleList(DecoderLayer(*args) for _ in range(cfg["dec"]))
        self.dec_norm = nn.LayerNorm(d)
        self.query_embed = nn.Embedding(cfg["queries"], d)
        self.class_embed = nn.Linear(d, 2)
        self.lines_embed = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 6))
        self.d = d

    def forward(self, x):
        f = self.backbone(x)[self.layer]
        b, _, h, w = f.shape
        pos = sine_position(b, h, w, self.d).flatten(2).permute(2, 0, 1)  # [HW, B, d]
        src = self.input_proj(f).flatten(2).permute(2, 0, 1)
        for layer in self.enc:
            src = layer(src, pos)
        qpos = self.query_embed.weight.unsqueeze(1).repeat(1, b, 1)  # [Q, B, d]
        tgt = torch.zeros_like(qpos)
        hs = []
        for layer in self.dec:
            tgt = layer(tgt, src, pos, qpos)
            hs.append(self.dec_norm(tgt))
        hs = torch.stack(hs).transpose(1, 2)  # [L, B, Q, d]
        return self.class_embed(hs), self.lines_embed(hs)


PRESETS = {
    # LetrConfig::cpu(): ResNet-18 topology, widths 16/32/64, 3 stages, coarse = layer3.
    "cpu": dict(block="basic", layers=[2, 2, 2, 2], width=16, stages=3, train_from=0, layer1_num=2,
                d=64, heads=4, ffn=256, enc=2, dec=2, queries=4, hw=(96, 128)),
    # LetrConfig::paper(): ResNet-50, coarse = layer4, stem and layer1 frozen (DETR).
    "paper": dict(block="bottleneck", layers=[3, 4, 6, 3], width=64, stages=4, train_from=2, layer1_num=3,
                  d=256, heads=8, ffn=2048, enc=6, dec=6, queries=4, hw=(386, 516)),
}


def match(logits, lines, target, cost_class=1.0, cost_line=5.0):
    """Optimal (query, target) pairs of one sample; brute force over permutations (Q = 4)."""
    p = logits.softmax(-1)[:, 0]
    cost = cost_line * torch.cdist(lines, target, p=1) - cost_class * p[:, None]
    q, t = cost.shape
    best, best_rows = None, None
    for rows in itertools.permutations(range(q), t):
        c = sum(float(cost[r, j]) for j, r in enumerate(rows))
        if best is None or c < best:
            best, best_rows = c, rows
    return list(best_rows), list(range(t))


def set_loss(logits, lines, targets, eos_coef=0.1, line_coef=5.0):
    """CE (no-object weight eos_coef) + line_coef x L1 / num_targets, over every layer."""
    num_layers, b, q, _ = logits.shape
    num_targets = max(sum(len(t) for t in targets), 1)
    weight = torch.tensor([1.0, eos_coef])
    total = 0.0
    with torch.no_grad():
        dl, dn = logits.detach(), lines.detach()
        matches = [[match(dl[l, i], dn[l, i], targets[i]) for i in range(b)] for l in range(num_layers)]
    for l in range(num_layers):
        cls = torch.ones(b, q, dtype=torch.long)
        src, tgt = [], []
        for i, (rows, cols) in enumerate(matches[l]):
            cls[i, rows] = 0
            src.append(lines[l, i, rows])
            tgt.append(targets[i][cols])
        ce = F.cross_entropy(logits[l].reshape(b * q, 2), cls.reshape(-1), weight=weight)
        l1 = (torch.cat(src) - torch.cat(tgt)).abs().sum() / num_targets
        total = total + ce + line_coef * l1
    return total


class Case:
    def __init__(self, preset, batch, train):
        torch.manual_seed(0)
        cfg = PRESETS[preset]
        self.model = Letr(cfg)
        h, w = cfg["hw"]
        self.x = torch.randn(batch, 3, h, w)
        self.targets = [torch.rand(4, 6) for _ in range(batch)]
        self.train = train
        if train:
            self.model.train()
            self.params = [p for p in self.model.parameters() if p.requires_grad]
            self.opt = torch.optim.AdamW(self.params, lr=1e-4, weight_decay=1e-4)
        else:
            self.model.eval()

    def step(self):
        if self.train:
            logits, lines = self.model(self.x)
            loss = set_loss(logits, lines, self.targets)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.params, 0.1)
            self.opt.step()
        else:
            with torch.inference_mode():
                self.model(self.x)


CASES = {
    "train-cpu-b16": ("cpu", 16, True),
    "train-cpu-b8": ("cpu", 8, True),
    "infer-cpu-b1": ("cpu", 1, False),
    "infer-paper-b1": ("paper", 1, False),
    "train-paper-b1": ("paper", 1, True),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    built = {}
    print(json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    for line in sys.stdin:
        parts = line.split()
        if not parts:
            continue
        name, iters = parts[0], int(parts[1])
        if name not in built:
            built[name] = Case(*CASES[name])
            built[name].step()  # first-use warm-up (allocations, oneDNN kernel selection)
        case = built[name]
        case.step()
        times = []
        for _ in range(iters):
            t0 = time.perf_counter()
            case.step()
            times.append((time.perf_counter() - t0) * 1e3)
        print(json.dumps({"case": name, "ms": times}), flush=True)


if __name__ == "__main__":
    main()
