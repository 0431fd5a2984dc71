"""Reference CPU timing of one Qwen3-VL forward in transformers, to compare with the Rust port.

From the repository root, with the venv of python/goldens/requirements.txt:

    .venv-goldens/bin/python python/goldens/bench_transformers.py --config small --runs 10 --json
    .venv-goldens/bin/python python/goldens/bench_transformers.py --config tiny --print-config

It builds `Qwen3VLModel` (random init, fp32, eager attention) from one of the configs below and times
`model(input_ids, attention_mask, pixel_values, image_grid_thw, use_cache=False)` under
torch.no_grad: vision tower (patch embed, blocks, merger, deepstack mergers) + text decoder with
deepstack injection + final norm, no lm_head. Input: one 224x224 image as random pixel_values with
grid (1, 14, 14) -> 196 patches, 49 merged image tokens, inside a chat prompt with 40 random text
tokens (sequence length 99). 3 warm-up runs, then --runs timed runs with time.perf_counter.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import transformers
from transformers import Qwen3VLConfig
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLModel

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_goldens  # noqa: E402

# The tiny config is the golden checkpoint's own, so the two cannot drift apart.
TINY_CONFIG = make_goldens.QWEN3VL_TINY_CONFIG

# A "small" Qwen3-VL: real vocabulary and special-token ids, 8 text layers, 4 vision blocks.
SMALL_CONFIG = {
    "text_config": {
        "vocab_size": 151936,
        "hidden_size": 1024,
        "intermediate_size": 3072,
        "num_hidden_layers": 8,
        "num_attention_heads": 16,
        "num_key_value_heads": 8,
        "head_dim": 64,
        "rope_theta": 5000000.0,
        "rope_scaling": {"rope_type": "default", "mrope_section": [12, 10, 10], "mrope_interleaved": True},
        "rms_norm_eps": 1e-6,
        "max_position_embeddings": 4096,
        "tie_word_embeddings": True,
        "hidden_act": "silu",
    },
    "vision_config": {
        "depth": 4,
        "hidden_size": 512,
        "intermediate_size": 2048,
        "num_heads": 8,
        "patch_size": 16,
        "temporal_patch_size": 2,
        "spatial_merge_size": 2,
        "in_channels": 3,
        "out_hidden_size": 1024,
        "num_position_embeddings": 2304,
        "deepstack_visual_indexes": [1, 2, 3],
        "hidden_act": "gelu_pytorch_tanh",
    },
    "image_token_id": 151655,
    "video_token_id": 151656,
    "vision_start_token_id": 151652,
    "vision_end_token_id": 151653,
    "tie_word_embeddings": True,
}

CONFIGS = {"tiny": TINY_CONFIG, "small": SMALL_CONFIG}

# Prompt skeleton ids per config: <|im_start|> "user" "\n" ... <|im_end|> "\n" <|im_start|> "assistant" "\n".
# For "small" these are the real Qwen3 ids; for "tiny" any regular ids of the tiny vocab will do.
PROMPT_IDS = {
    "tiny": {"im_start": 501, "im_end": 502, "user": 291, "assistant": 347, "newline": 198, "n_regular": 500},
    "small": {"im_start": 151644, "im_end": 151645, "user": 872, "assistant": 77091, "newline": 198,
              "n_regular": 151643},
}
IMAGE_GRID = (1, 14, 14)  # a 224x224 image with patch 16
N_TEXT = 40


def build_inputs(name: str, cfg: dict) -> dict[str, torch.Tensor]:
    ids = PROMPT_IDS[name]
    gen = torch.Generator().manual_seed(0)
    t, h, w = IMAGE_GRID
    merge = cfg["vision_config"]["spatial_merge_size"]
    n_image = t * h * w // (merge * merge)
    text = torch.randint(0, ids["n_regular"], (N_TEXT,), generator=gen).tolist()
    seq = (
        [ids["im_start"], ids["user"], ids["newline"], cfg["vision_start_token_id"]]
        + [cfg["image_token_id"]] * n_image
        + [cfg["vision_end_token_id"]]
        + text
        + [ids["im_end"], ids["newline"], ids["im_start"], ids["assistant"], ids["newline"]]
    )
    vc = cfg["vision_config"]
    patch_dim = vc["in_channels"] * vc["temporal_patch_size"] * vc["patch_size"] ** 2
    input_ids = torch.tensor([seq], dtype=torch.long)
    return {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "pixel_values": torch.randn((t * h * w, patch_dim), generator=gen),
        "image_grid_thw": torch.tensor([IMAGE_GRID], dtype=torch.long),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=sorted(CONFIGS), default="tiny")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the results")
    parser.add_argument("--print-config", action="store_true", help="print Qwen3VLConfig.to_dict() as JSON and exit")
    args = parser.parse_args()

    cfg = CONFIGS[args.config]
    config = Qwen3VLConfig(**json.loads(json.dumps(cfg)))
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2, sort_keys=True))
        return

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    transformers.logging.set_verbosity_error()
    model = Qwen3VLModel._from_config(config, attn_implementation="eager", dtype=torch.float32).eval()
    assert model.visual.config._attn_implementation == "eager"
    assert model.language_model.config._attn_implementation == "eager"
    inputs = build_inputs(args.config, cfg)
    seq_len = inputs["input_ids"].shape[1]

    times = []
    with torch.no_grad():
        for i in range(args.warmup + args.runs):
            start = time.perf_counter()
            out = model(**inputs, use_cache=False)
            elapsed = time.perf_counter() - start
            if i >= args.warmup:
                times.append(elapsed * 1000.0)
    assert out.last_hidden_state.shape == (1, seq_len, cfg["text_config"]["hidden_size"])

    ms = np.array(times)
    result = {
        "config": args.config,
        "median_ms": round(float(np.median(ms)), 3),
        "p10_ms": round(float(np.percentile(ms, 10)), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "runs": args.runs,
        "threads": args.threads,
        "seq_len": seq_len,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
    }
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"transformers Qwen3VLModel forward [{args.config}, {n_params / 1e6:.1f}M params, seq_len {seq_len}, "
        f"{IMAGE_GRID[1] * IMAGE_GRID[2]} patches, {args.threads} threads]: median {result['median_ms']:.2f} ms, "
        f"p10 {result['p10_ms']:.2f} ms, p90 {result['p90_ms']:.2f} ms over {args.runs} runs"
    )
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
