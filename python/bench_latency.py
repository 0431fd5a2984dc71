"""PyTorch-eager side of `dualcot bench latency` (the paper's Table 3).

`dualcot bench latency --reference PYTHON` writes a spec (the VLM's config.json, the DiT shape,
the exact token sequences of the three variants, image grids, runs, threads) and runs

    PYTHON python/bench_latency.py --spec SPEC.json

with a Python that has torch and transformers (python/goldens/requirements.txt). It builds
transformers' own `Qwen3VLForConditionalGeneration` from that config (random init, eager attention)
and a plain torch DiT of the same shape as dualcot's action head (random init), and times, like the
Rust side, each variant as VLM stage / action head / total over interleaved runs after warm-up:

- non-CoT: one forward of `Qwen3VLModel` over the prompt (image + instruction);
- AR-CoT: prefill with a `DynamicCache`, then L greedy steps (lm_head on the last hidden state,
  argmax, the id read on the host, one-token forward); the head cross-attends to prompt +
  generated hidden states;
- parallel CoT: the same forward over the sequence with M + N learnable query vectors spliced into
  the input embeddings (positions from `get_rope_index` on the placeholder ids);
- action head: cross-attention K/V of the VLM states once per chunk (as dualcot does), then K
  Euler steps a <- a + v(a, k/K)/K.

The last output line is one JSON object: {"variants": {"non_cot" | "ar_cot" | "parallel_cot":
{"vlm_ms", "head_ms", "total_ms", "vlm": {...}, "samples": {"vlm": [ms, ...], ...}, ...}},
"params": {"vlm", "head"}, "torch", "transformers"}.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import transformers
from transformers import Qwen3VLConfig
from transformers.cache_utils import DynamicCache
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLForConditionalGeneration

TIME_PROJ_DIM = 256  # sinusoidal width fed to the timestep MLP
TIME_BUCKETS = 1000.0  # t is embedded as the bucket floor(t * 1000)


def sinusoidal(x: torch.Tensor, width: int) -> torch.Tensor:
    half = width // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float32, device=x.device) * (-math.log(10000.0) / half))
    args = x.float().unsqueeze(-1) * freqs
    return torch.cat([args.cos(), args.sin()], dim=-1)


class Attention(nn.Module):
    def __init__(self, width: int, kv_dim: int, heads: int, head_dim: int):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.to_q = nn.Linear(width, width)
        self.to_k = nn.Linear(kv_dim, width)
        self.to_v = nn.Linear(kv_dim, width)
        self.to_out = nn.Linear(width, width)

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, length, _ = x.shape
        return x.view(b, length, self.heads, self.head_dim).transpose(1, 2)

    def keys_values(self, source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.split(self.to_k(source)), self.split(self.to_v(source))

    def forward(self, x, k, v, mask=None):
        b, length, _ = x.shape
        q = self.split(self.to_q(x))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=1.0 / math.sqrt(self.head_dim))
        return self.to_out(out.transpose(1, 2).reshape(b, length, self.heads * self.head_dim))


class Block(nn.Module):
    """AdaLN (no affine, then x(1 + scale) + shift) -> cross- or self-attention; LN -> GELU(tanh) FF."""

    def __init__(self, width: int, vlm_dim: int, heads: int, head_dim: int, cross: bool):
        super().__init__()
        self.width, self.cross = width, cross
        self.norm1 = nn.Linear(width, 2 * width)
        self.attn1 = Attention(width, vlm_dim if cross else width, heads, head_dim)
        self.norm3 = nn.LayerNorm(width, eps=1e-5)
        self.ff_in = nn.Linear(width, 4 * width)
        self.ff_out = nn.Linear(4 * width, width)

    def forward(self, x, temb_act, kv, mask):
        scale, shift = self.norm1(temb_act).chunk(2, dim=1)
        h = F.layer_norm(x, (self.width,), eps=1e-5) * (1 + scale[:, None]) + shift[:, None]
        if self.cross:
            attn = self.attn1(h, kv[0], kv[1], mask)
        else:
            k, v = self.attn1.keys_values(h)
            attn = self.attn1(h, k, v)
        x = x + attn
        return x + self.ff_out(F.gelu(self.ff_in(self.norm3(x)), approximate="tanh"))


class Dit(nn.Module):
    """The GR00T-style flow-matching DiT of dualcot's policy: [state token, future tokens, action
    tokens], even blocks cross-attend to the VLM states, odd blocks self-attend."""

    def __init__(self, cfg: dict, vlm_dim: int, action_dim: int, state_dim: int | None):
        super().__init__()
        w = cfg["heads"] * cfg["head_dim"]
        self.width, self.action_dim = w, action_dim
        self.time_linear_1 = nn.Linear(TIME_PROJ_DIM, w)
        self.time_linear_2 = nn.Linear(w, w)
        self.blocks = nn.ModuleList(
            Block(w, vlm_dim, cfg["heads"], cfg["head_dim"], cross=i % 2 == 0) for i in range(cfg["layers"])
        )
        self.proj_out_1 = nn.Linear(w, 2 * w)
        self.proj_out_2 = nn.Linear(w, cfg["output_dim"])
        self.enc1 = nn.Linear(action_dim, w)
        self.enc2 = nn.Linear(2 * w, w)
        self.enc3 = nn.Linear(w, w)
        self.state_encoder = (
            nn.Sequential(nn.Linear(state_dim, cfg["state_hidden"]), nn.ReLU(), nn.Linear(cfg["state_hidden"], w))
            if state_dim
            else None
        )
        self.dec1 = nn.Linear(cfg["output_dim"], cfg["decoder_hidden"])
        self.dec2 = nn.Linear(cfg["decoder_hidden"], action_dim)
        f = cfg["future_tokens"]
        self.future = nn.Parameter(torch.randn(f, w) * 0.02) if f > 0 else None
        self.position = nn.Parameter(torch.randn(cfg["max_horizon"], w) * 0.02)

    def context(self, h_vlm: torch.Tensor, mask: torch.Tensor | None):
        h_vlm = h_vlm.to(self.position.dtype)
        kv = [b.attn1.keys_values(h_vlm) for b in self.blocks if b.cross]
        if mask is not None:
            mask = (mask != 0).view(mask.shape[0], 1, 1, mask.shape[1])
        return kv, mask

    def velocity(self, ctx, noisy, t, state):
        kv, mask = ctx
        b, horizon, _ = noisy.shape
        dtype, w = self.position.dtype, self.width
        bucket = torch.floor(t * TIME_BUCKETS)
        temb = self.time_linear_2(F.silu(self.time_linear_1(sinusoidal(bucket, TIME_PROJ_DIM).to(dtype))))
        temb_act = F.silu(temb)
        tau = sinusoidal(bucket, w).to(dtype)[:, None].expand(b, horizon, w)
        actions = self.enc3(F.silu(self.enc2(torch.cat([self.enc1(noisy), tau], dim=-1))))
        tokens = []
        if self.state_encoder is not None:
            tokens.append(self.state_encoder(state)[:, None])
        if self.future is not None:
            tokens.append(self.future[None].expand(b, -1, -1))
        tokens.append(actions + self.position[:horizon][None])
        x = torch.cat(tokens, dim=1)
        cross = iter(kv)
        for block in self.blocks:
            x = block(x, temb_act, next(cross) if block.cross else None, mask if block.cross else None)
        shift, scale = self.proj_out_1(temb_act).chunk(2, dim=1)
        x = F.layer_norm(x, (w,), eps=1e-6) * (1 + scale[:, None]) + shift[:, None]
        x = self.proj_out_2(x[:, -horizon:])
        return self.dec2(F.relu(self.dec1(x)))

    def sample(self, ctx, state, horizon: int, steps: int) -> torch.Tensor:
        batch = ctx[0][0][0].shape[0]  # block 0 always cross-attends: its K is [B, heads, S, d]
        device, dtype = self.position.device, self.position.dtype
        a = torch.randn(batch, horizon, self.action_dim, device=device).to(dtype)
        for k in range(steps):
            t = torch.full((batch,), k / steps, device=device)
            a = a + self.velocity(ctx, a, t, state) * (1.0 / steps)
        return a


class Variants:
    """The three VLM stages on one model, and the shared head stage."""

    def __init__(self, spec: dict, device: torch.device, dtype: torch.dtype):
        transformers.logging.set_verbosity_error()
        config = Qwen3VLConfig(**spec["vlm_config"])
        torch.manual_seed(0)
        self.vl = Qwen3VLForConditionalGeneration._from_config(config, attn_implementation="eager", dtype=dtype)
        self.vl = self.vl.to(device).eval()
        d = config.text_config.hidden_size
        self.head = Dit(spec["dit"], d, spec["action_dim"], spec["state_dim"]).to(device, dtype).eval()
        seq = spec["sequences"]
        self.q_vis, self.q_lin = seq["parallel_cot"]["q_vis"], seq["parallel_cot"]["q_lin"]
        self.queries = (
            torch.randn(self.q_vis[1] - self.q_vis[0] + self.q_lin[1] - self.q_lin[0], d, device=device) * 0.02
        ).to(dtype)
        self.ids = {k: torch.tensor([v["ids"]], device=device) for k, v in seq.items()}
        self.cot_tokens = seq["ar_cot"]["cot_tokens"]
        vc = config.vision_config
        grids = spec["image_grids"]
        patches = sum(t * h * w for t, h, w in grids)
        patch_dim = vc.in_channels * vc.temporal_patch_size * vc.patch_size**2
        self.pixels = torch.randn(patches, patch_dim, device=device).to(dtype)
        self.grid = torch.tensor(grids, device=device)
        self.state = torch.zeros(1, spec["state_dim"], device=device).to(dtype) if spec["state_dim"] else None
        self.horizon, self.steps = spec["horizon"], spec["euler_steps"]

    def vlm(self, key: str):
        model, ids = self.vl.model, self.ids[key]
        if key == "non_cot":
            mask = torch.ones_like(ids)
            out = model(
                input_ids=ids, attention_mask=mask, pixel_values=self.pixels, image_grid_thw=self.grid, use_cache=False
            )
            return out.last_hidden_state, mask
        if key == "parallel_cot":
            mask = torch.ones_like(ids)
            embeds = model.get_input_embeddings()(ids)
            (a, b), (c, e) = self.q_vis, self.q_lin
            embeds[:, a:b] = self.queries[: b - a]
            embeds[:, c:e] = self.queries[b - a :]
            positions, _ = model.get_rope_index(ids, self.grid, None, attention_mask=mask)
            out = model(
                inputs_embeds=embeds,
                attention_mask=mask,
                position_ids=positions,
                pixel_values=self.pixels,
                image_grid_thw=self.grid,
                use_cache=False,
            )
            h = out.last_hidden_state
            _h_vis, _h_lin = h[:, a:b], h[:, c:e]  # what the CoT streams would read
            return h, mask
        # AR-CoT: greedy generation with a KV cache, keeping every final hidden state
        cache = DynamicCache()
        out = model(input_ids=ids, pixel_values=self.pixels, image_grid_thw=self.grid, past_key_values=cache, use_cache=True)
        h = out.last_hidden_state
        hidden, position = [h], ids.shape[1]
        for _ in range(self.cot_tokens):
            token = self.vl.lm_head(h[:, -1:]).argmax(-1)
            _id = int(token[0, 0])  # read on the host each step, as a stopping check must (dualcot does too)
            cache_position = torch.tensor([position], device=ids.device)
            out = model(input_ids=token, past_key_values=cache, use_cache=True, cache_position=cache_position)
            h = out.last_hidden_state
            hidden.append(h)
            position += 1
        return torch.cat(hidden, dim=1), None

    def act(self, h, mask):
        return self.head.sample(self.head.context(h, mask), self.state, self.horizon, self.steps)


def summary(ms: list[float]) -> dict:
    a = np.array(ms)
    return {
        "median_ms": float(np.median(a)),
        "p10_ms": float(np.percentile(a, 10)),
        "p90_ms": float(np.percentile(a, 90)),
        "runs": len(ms),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", required=True, help="JSON written by dualcot bench latency")
    args = parser.parse_args()
    with open(args.spec) as f:
        spec = json.load(f)
    torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[spec["dtype"]]

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    v = Variants(spec, device, dtype)
    keys = ["non_cot", "ar_cot", "parallel_cot"]
    samples = {k: {"vlm": [], "head": [], "total": []} for k in keys}
    context_len = {}
    with torch.no_grad():
        for run in range(spec["warmup"] + spec["runs"]):
            for k in keys:
                sync()
                start = time.perf_counter()
                h, mask = v.vlm(k)
                sync()
                mid = time.perf_counter()
                chunk = v.act(h, mask)
                sync()
                end = time.perf_counter()
                assert chunk.shape == (1, spec["horizon"], spec["action_dim"])
                context_len[k] = h.shape[1]
                if run >= spec["warmup"]:
                    s = samples[k]
                    s["vlm"].append((mid - start) * 1e3)
                    s["head"].append((end - mid) * 1e3)
                    s["total"].append((end - start) * 1e3)
    variants = {}
    for k in keys:
        parts = {p: summary(samples[k][p]) for p in ("vlm", "head", "total")}
        variants[k] = (
            {f"{p}_ms": parts[p]["median_ms"] for p in parts}
            | parts
            | {"context_len": context_len[k], "samples": samples[k]}
        )
    result = {
        "variants": variants,
        "params": {
            "vlm": sum(p.numel() for p in v.vl.parameters()),
            "head": sum(p.numel() for p in v.head.parameters()),
        },
        "device": spec["device"],
        "dtype": spec["dtype"],
        "threads": spec["threads"],
        "torch": torch.__version__,
        "transformers": transformers.__version__,
    }
    for k in keys:
        r = variants[k]
        print(f"PyTorch eager {k}: VLM {r['vlm_ms']:.2f} ms + head {r['head_ms']:.2f} ms = {r['total_ms']:.2f} ms")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
