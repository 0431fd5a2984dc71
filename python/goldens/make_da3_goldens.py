"""Tiny random Depth Anything 3 encoders and reference ("golden") outputs for the Rust DA3 tests.

Run from the repository root (a few seconds on 2 CPU cores):

    python3 -m venv /var/tmp/da3-venv
    /var/tmp/da3-venv/bin/pip install -r python/goldens/requirements-da3.txt
    /var/tmp/da3-venv/bin/pip install --no-deps depth-anything-3==0.1.1
    /var/tmp/da3-venv/bin/python python/goldens/make_da3_goldens.py

`depth-anything-3` is installed without its dependencies: its import list pulls open3d, xformers,
gradio and more, none of which the encoder or the input processor use. No weights are downloaded:
the models are the package's own `DinoVisionTransformer` built from small configs here and
re-initialised with seeded values.

Written (all deleted and regenerated; the run is deterministic, fixed seeds, one CPU thread, fp32):

- fixtures/da3_tiny/{config.json, model.safetensors}: the any-view model (camera tokens,
  alternating local/global attention, QK-norm, 2-D RoPE, concatenated features), keys under
  `model.backbone.pretrained.` as in the official checkpoints, plus one head tensor the encoder
  must ignore.
- fixtures/da3_tiny_mono/{config.json, model.safetensors}: the monocular layout (no alternation,
  no RoPE, cat_token off) with the giant's SwiGLU feed-forward, keys under the same prefix.
- fixtures/goldens/da3_encoder.safetensors: per case `{case}.pixels` (bf16, exactly representable,
  fed to both sides as f32), `{case}.layer{N}` (f32 `[B, S, P, C]`), `{case}.ref_view` (int64
  `[B]`, the reference view the package chose, when it chose one).
- fixtures/goldens/da3_preprocess.safetensors: per case `{case}.image` (u8 HWC input),
  `{case}.resized` (u8 HWC after the package's cv2 resizes), `{case}.params` ([process_res,
  method index]); `end_to_end` also has `.pixels` (f32 CHW after ImageNet normalisation) and
  `.layer{N}`, the tiny model's features of those pixels; `views.image{0,1}` and `views.pixels`
  (`[2, 3, H, W]`) are two views of different shapes through the processor together.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

import depth_anything_3.model.dinov2.vision_transformer as vt
from depth_anything_3.model.dinov2.vision_transformer import DinoVisionTransformer
from depth_anything_3.utils.io.input_processor import InputProcessor

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "fixtures"
PREFIX = "model.backbone.pretrained."
# `{case}.params` of the preprocessing goldens: [process_res, index into METHODS]
METHODS = ["upper_bound_resize", "upper_bound_crop", "lower_bound_resize", "lower_bound_crop"]

# The encoder configs in the JSON layout the Rust side reads (`encoder` of config.json).
TINY = dict(
    name="tiny",
    embed_dim=32,
    depth=5,
    num_heads=2,
    mlp_ratio=2.0,
    ffn="mlp",
    patch_size=14,
    img_size=56,
    out_layers=[1, 3, 4],
    # the three switches start at different blocks so that each one is tested on its own
    alt_start=2,
    qknorm_start=1,
    rope_start=3,
    rope_freq=100.0,
    cat_token=True,
)
MONO = dict(
    name="tiny-mono",
    embed_dim=16,
    depth=2,
    num_heads=2,
    mlp_ratio=4.0,
    # the giant's SwiGLU feed-forward, tested here (no fixture has the giant's shape)
    ffn="swiglu",
    patch_size=14,
    img_size=42,
    out_layers=[0, 1],
    alt_start=-1,
    qknorm_start=-1,
    rope_start=-1,
    rope_freq=100.0,
    cat_token=False,
)


def build(cfg: dict, seed: int) -> DinoVisionTransformer:
    torch.manual_seed(seed)
    model = DinoVisionTransformer(
        img_size=cfg["img_size"],
        patch_size=cfg["patch_size"],
        embed_dim=cfg["embed_dim"],
        depth=cfg["depth"],
        num_heads=cfg["num_heads"],
        mlp_ratio=cfg["mlp_ratio"],
        ffn_layer="swiglufused" if cfg["ffn"] == "swiglu" else cfg["ffn"],
        alt_start=cfg["alt_start"],
        qknorm_start=cfg["qknorm_start"],
        rope_start=cfg["rope_start"],
        rope_freq=cfg["rope_freq"],
        cat_token=cfg["cat_token"],
    ).eval()
    # seeded, non-trivial values: every parameter matters and none is the identity
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.copy_(0.5 + 0.5 * torch.rand_like(p))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            elif name.endswith("bias"):
                p.copy_(0.05 * torch.randn_like(p))
            elif p.dim() >= 2 and name.endswith("weight"):
                fan_in = p[0].numel()
                p.copy_(torch.randn_like(p) / fan_in**0.5)
            else:  # cls / camera tokens, position embedding
                p.copy_(0.5 * torch.randn_like(p))
    return model


def save_checkpoint(model: DinoVisionTransformer, cfg: dict, out: Path, extra: dict) -> None:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    tensors = {PREFIX + k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    tensors.update(extra)
    save_file(tensors, str(out / "model.safetensors"))
    config = {"model_name": "da3-" + cfg["name"], "encoder": cfg}
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")


class RefViewRecorder:
    """Wraps the package's reference-view selection to record what it chose."""

    def __init__(self):
        self.chosen = None
        self.inner = vt.select_reference_view

    def __call__(self, x, strategy="saddle_balanced"):
        self.chosen = self.inner(x, strategy=strategy)
        return self.chosen


def encoder_case(model, cfg, name, pixels, goldens, recorder):
    """Runs the package's get_intermediate_layers on bf16-exact pixels `[B, S, 3, H, W]`."""
    pixels = pixels.to(torch.bfloat16)
    recorder.chosen = None
    with torch.no_grad():
        outputs, _ = model.get_intermediate_layers(pixels.float(), cfg["out_layers"])
    goldens[f"{name}.pixels"] = pixels.contiguous()
    for layer, (feat, _cam) in zip(cfg["out_layers"], outputs):
        goldens[f"{name}.layer{layer}"] = feat.contiguous()
    if recorder.chosen is not None:
        goldens[f"{name}.ref_view"] = recorder.chosen.to(torch.int64).contiguous()
    return outputs


def smooth_image(rng, h, w):
    """A random but image-like u8 picture (smooth gradients plus noise)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    chans = []
    for c in range(3):
        fy, fx, ph = rng.uniform(0.05, 0.4), rng.uniform(0.05, 0.4), rng.uniform(0, 6.28)
        base = 128 + 90 * np.sin(fy * yy + ph) * np.cos(fx * xx + c)
        chans.append(base + rng.normal(0, 12, (h, w)))
    return np.clip(np.stack(chans, -1), 0, 255).astype(np.uint8)


def main() -> None:
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    recorder = RefViewRecorder()
    vt.select_reference_view = recorder

    tiny = build(TINY, seed=0)
    mono = build(MONO, seed=1)
    # a head tensor in the checkpoint: the encoder must load around it
    head = {"model.head.scratch.output_conv2.0.weight": torch.zeros(2, 2)}
    save_checkpoint(tiny, TINY, FIXTURES / "da3_tiny", head)
    save_checkpoint(mono, MONO, FIXTURES / "da3_tiny_mono", {})

    g = torch.Generator().manual_seed(1234)
    randn = lambda *shape: torch.randn(*shape, generator=g)
    goldens: dict[str, torch.Tensor] = {}
    # 56x56 is the position grid itself: the package skips the interpolation
    encoder_case(tiny, TINY, "square_native", randn(1, 1, 3, 56, 56), goldens, recorder)
    encoder_case(tiny, TINY, "nonsquare", randn(1, 1, 3, 42, 70), goldens, recorder)
    encoder_case(tiny, TINY, "upsampled", randn(1, 1, 3, 70, 56), goldens, recorder)
    encoder_case(tiny, TINY, "batch2", randn(2, 1, 3, 28, 42), goldens, recorder)
    encoder_case(tiny, TINY, "two_views", randn(1, 2, 3, 28, 42), goldens, recorder)
    # three views: the package picks a reference view and reorders; scale the views apart so
    # that it picks one other than the first
    three = randn(2, 3, 3, 28, 14) * torch.tensor([1.0, 3.0, 0.3]).view(1, 3, 1, 1, 1)
    encoder_case(tiny, TINY, "three_views", three, goldens, recorder)
    assert "three_views.ref_view" in goldens
    encoder_case(mono, MONO, "mono_nonsquare", randn(1, 1, 3, 28, 42), goldens, recorder)
    print("three_views reference views:", goldens["three_views.ref_view"].tolist())
    save_file(goldens, str(FIXTURES / "goldens" / "da3_encoder.safetensors"))

    # preprocessing: (case, H, W, process_res, method); the comments say which cv2 paths run
    proc = InputProcessor()
    rng = np.random.default_rng(7)
    cases = [
        ("end_to_end", 75, 100, 56, "upper_bound_resize"),  # INTER_AREA 100x75 -> 56x42
        ("area_fast3", 42, 84, 28, "upper_bound_resize"),  # exact 3x: cv2's integer-area path
        ("area_fast2", 28, 56, 28, "upper_bound_resize"),  # exact 2x
        ("cubic_up", 20, 30, 56, "upper_bound_resize"),  # INTER_CUBIC up, then 56x37 -> 56x42
        ("area_round", 61, 90, 40, "upper_bound_resize"),  # 40x27 -> 42x28 (INTER_CUBIC)
        ("lower_crop", 50, 37, 30, "lower_bound_crop"),  # cubic up to 30x41, crop to 28x28
        ("lower_resize", 90, 64, 42, "lower_bound_resize"),  # area down to 42x59 -> 42x56
        ("upper_crop", 40, 73, 60, "upper_bound_crop"),  # area 73x40 -> 60x33, crop 56x28
        ("native", 42, 56, 56, "upper_bound_resize"),  # already 56x42: no resize at all
    ]
    pre: dict[str, torch.Tensor] = {}
    for name, h, w, res, method in cases:
        img = smooth_image(rng, h, w)
        pixels, _, _ = proc([img], process_res=res, process_res_method=method, num_workers=1)
        pixels = pixels[0]  # [3, H', W']
        pil = proc._load_image(img)
        pil = proc._resize_image(pil, res, method)
        pil = (
            proc._make_divisible_by_resize(pil, 14)
            if method.endswith("resize")
            else proc._make_divisible_by_crop(pil, 14)
        )
        resized = np.asarray(pil)
        assert resized.shape[:2] == tuple(pixels.shape[1:]), name
        pre[f"{name}.image"] = torch.from_numpy(img.copy())
        pre[f"{name}.resized"] = torch.from_numpy(resized.copy())
        if name == "end_to_end":  # the normalisation is checked on one case
            pre[f"{name}.pixels"] = pixels.contiguous()
        pre[f"{name}.params"] = torch.tensor([res, METHODS.index(method)])
        print(f"preprocess {name}: {w}x{h} -> {resized.shape[1]}x{resized.shape[0]} ({method})")
    # two views of different shapes: both come out of the resize at different sizes and the
    # package centre-crops them to the smaller height and width
    views = [smooth_image(rng, 50, 70), smooth_image(rng, 60, 60)]
    pixels, _, _ = proc(views, process_res=42, process_res_method="upper_bound_resize", num_workers=1)
    pre["views.image0"] = torch.from_numpy(views[0])
    pre["views.image1"] = torch.from_numpy(views[1])
    pre["views.pixels"] = pixels.contiguous()
    print(f"preprocess views: 70x50 and 60x60 -> {tuple(pixels.shape)}")
    # the tiny model on the end-to-end image
    with torch.no_grad():
        outs, _ = tiny.get_intermediate_layers(pre["end_to_end.pixels"][None, None], TINY["out_layers"])
    for layer, (feat, _cam) in zip(TINY["out_layers"], outs):
        pre[f"end_to_end.layer{layer}"] = feat.contiguous()
    save_file(pre, str(FIXTURES / "goldens" / "da3_preprocess.safetensors"))
    total = sum(
        p.stat().st_size
        for p in [
            FIXTURES / "da3_tiny" / "model.safetensors",
            FIXTURES / "da3_tiny_mono" / "model.safetensors",
            FIXTURES / "goldens" / "da3_encoder.safetensors",
            FIXTURES / "goldens" / "da3_preprocess.safetensors",
        ]
    )
    print(f"fixtures written, {total / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
