"""Times the depth-anything-3 package's encoder (`DinoVisionTransformer.get_intermediate_layers`)
on random weights, for `dualcot bench da3 --reference PYTHON`. The encoder config comes as JSON
in the Rust `Da3Config` layout; prints one JSON line with the median / p10 / p90 in ms.

    /var/tmp/da3-venv/bin/python python/goldens/bench_da3.py --config '{...}' --height 504 --width 504
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from importlib.metadata import version

import numpy as np
import torch

from depth_anything_3.model.dinov2.vision_transformer import DinoVisionTransformer


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--height", type=int, default=504)
    ap.add_argument("--width", type=int, default=504)
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    logging.disable(logging.CRITICAL)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    c = json.loads(a.config)
    model = DinoVisionTransformer(
        img_size=c["img_size"],
        patch_size=c["patch_size"],
        embed_dim=c["embed_dim"],
        depth=c["depth"],
        num_heads=c["num_heads"],
        mlp_ratio=c["mlp_ratio"],
        ffn_layer="swiglufused" if c["ffn"] == "swiglu" else "mlp",
        alt_start=c["alt_start"],
        qknorm_start=c["qknorm_start"],
        rope_start=c["rope_start"],
        rope_freq=c["rope_freq"],
        cat_token=c["cat_token"],
    ).eval()
    x = torch.randn(1, a.views, 3, a.height, a.width)
    times = []
    with torch.inference_mode():
        for i in range(a.warmup + a.runs):
            start = time.perf_counter()
            model.get_intermediate_layers(x, c["out_layers"])
            if i >= a.warmup:
                times.append((time.perf_counter() - start) * 1e3)
    print(
        json.dumps(
            {
                "median_ms": float(np.median(times)),
                "p10_ms": float(np.percentile(times, 10)),
                "p90_ms": float(np.percentile(times, 90)),
                "runs": len(times),
                "times_ms": times,
                "torch": torch.__version__,
                "package": version("depth-anything-3"),
            }
        )
    )


if __name__ == "__main__":
    main()
