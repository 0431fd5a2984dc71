"""Reference ("golden") outputs of starVLA's flow-matching action head for the Rust tests.

Run from the repository root (a few seconds on 2 CPU cores):

    python3 -m venv .venv-dit-goldens
    .venv-dit-goldens/bin/pip install --no-cache-dir -r python/goldens/requirements-dit.txt
    git clone https://github.com/starVLA/starVLA /tmp/starvla && git -C /tmp/starvla checkout 0ed0aad
    .venv-dit-goldens/bin/python python/goldens/make_dit_goldens.py --starvla /tmp/starvla

`--starvla` is a starVLA checkout at commit 0ed0aad2c83f587714f6167ef60cf7218b786590. No starVLA code
is copied into this repository: the script checks the sha256 of the three files it uses
(`GR00T_ActionHeader.py`, `flow_matching_head/cross_attention_dit.py`,
`flow_matching_head/action_encoder.py`) and imports them unmodified. starVLA's package
`__init__` files (which pull in the VLM backbones, training code and more) are not run: empty
package modules pointing at the checkout's directories stand in for them.

The head is starVLA's own `FlowmatchingActionHead` (the QwenGR00T action model: diffusers-based
DiT with AdaLayerNorm, cross-attention to the VLM hidden states, optional interleaved
self-attention) at tiny sizes, built from the `config.yaml` written next to its checkpoint and
re-initialised with seeded non-trivial values. Nothing is downloaded.

Everything under fixtures/goldens/starvla_dit is deleted and regenerated, and the section
"starVLA action-head goldens" at the end of fixtures/goldens/README.md is rewritten (appended
when missing). The run is deterministic (fixed seeds, one CPU thread, fp32, eval mode): running
it twice gives byte-identical files.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import shutil
import sys
import types
from pathlib import Path

import torch
import yaml
from safetensors.torch import save_file

REPO = Path(__file__).resolve().parents[2]
OUT_DIR = REPO / "fixtures" / "goldens" / "starvla_dit"
README = REPO / "fixtures" / "goldens" / "README.md"
README_HEADING = "## starVLA action-head goldens (`starvla_dit/`)"

STARVLA_COMMIT = "0ed0aad2c83f587714f6167ef60cf7218b786590"
ACTION_MODEL_DIR = "starVLA/model/modules/action_model"
# The three files imported from the checkout, as they are at STARVLA_COMMIT.
STARVLA_FILES = {
    f"{ACTION_MODEL_DIR}/GR00T_ActionHeader.py": "a01c7ca048589835a23bf46cf670275dfa643a1fb2da0bafd14654e1a57236e5",
    f"{ACTION_MODEL_DIR}/flow_matching_head/cross_attention_dit.py": "36cbf839faaaeb00d8c9cc44fbd6ce73c487949d7f7f09728f29cc6ace08c6db",
    f"{ACTION_MODEL_DIR}/flow_matching_head/action_encoder.py": "c88c409e5db16eab2f64d50efb159fb8a943527a4673461106035dc55e8708bf",
}
# The versions in requirements-dit.txt (a different version only warns: the README records what ran).
PINNED = {"torch": "2.11.0", "transformers": "4.57.6", "diffusers": "0.39.0", "safetensors": "0.8.0", "yaml": "6.0.5"}

# The framework holds the head as `self.action_model`; the backbone as `self.qwen_vl_interface`.
HEAD_PREFIX = "action_model."
DUMMY_BACKBONE_KEY = "qwen_vl_interface.model.dummy.weight"

# The DiT size registered at run time in GR00T_ActionHeader.DiTConfig (the file is not edited).
DIT_TINY = {"input_embedding_dim": 16, "attention_head_dim": 8, "num_attention_heads": 2}

B, S = 3, 7  # batch, VLM sequence length
VLM_WIDTH = 64  # the tiny Qwen3-VL preset's text width, so a dualcot checkpoint can carry the head
T_VALUES = [0.0, 1.0, 0.537]  # the flow-matching times of the `loss` / `velocity` call

# (directory, interleave_self_attention, norm_elementwise_affine, state_dim)
CASES = [
    ("interleaved", True, False, 6),
    ("interleaved_affine", True, True, 6),
    ("all_cross", False, False, 6),
    ("all_cross_affine_nostate", False, True, None),
]


def action_model_config(interleave: bool, affine: bool, state_dim: int | None) -> dict:
    return {
        "action_model_type": "DiT-tiny",
        "hidden_size": 12,
        "add_pos_embed": True,
        "max_seq_len": 16,
        "action_dim": 5,
        "state_dim": state_dim,
        "action_horizon": 4,
        "repeated_diffusion_steps": 1,
        "noise_beta_alpha": 1.5,
        "noise_beta_beta": 1.0,
        "noise_s": 0.999,
        "num_timestep_buckets": 1000,
        "num_inference_timesteps": 4,
        "num_target_vision_tokens": 3,
        "diffusion_model_cfg": {
            "cross_attention_dim": VLM_WIDTH,
            "dropout": 0.2,
            "final_dropout": True,
            "interleave_self_attention": interleave,
            "norm_type": "ada_norm",
            "num_layers": 4,
            "output_dim": 24,
            "positional_embeddings": None,
            "norm_elementwise_affine": affine,
            "num_attention_heads": DIT_TINY["num_attention_heads"],
            "attention_head_dim": DIT_TINY["attention_head_dim"],
        },
    }


# ----------------------------------------------------------------------------------------------
# Importing the reference
# ----------------------------------------------------------------------------------------------


def verify_checkout(root: Path) -> None:
    for rel, expected in STARVLA_FILES.items():
        path = root / rel
        if not path.is_file():
            sys.exit(f"error: {path} not found (is --starvla a starVLA checkout at {STARVLA_COMMIT[:7]}?)")
        got = hashlib.sha256(path.read_bytes()).hexdigest()
        if got != expected:
            sys.exit(
                f"error: {path} differs from starVLA {STARVLA_COMMIT[:7]}: sha256 {got}, expected {expected}"
            )


def import_reference(root: Path):
    """Imports GR00T_ActionHeader (and through it the two flow_matching_head files) unmodified,
    with empty package modules in place of starVLA's package `__init__` files."""
    packages = [
        "starVLA",
        "starVLA.model",
        "starVLA.model.modules",
        "starVLA.model.modules.action_model",
        "starVLA.model.modules.action_model.flow_matching_head",
    ]
    for name in packages:
        if name in sys.modules:
            sys.exit(f"error: {name} is already imported")
        module = types.ModuleType(name)
        module.__path__ = [str(root.joinpath(*name.split(".")))]
        sys.modules[name] = module
    head_module = importlib.import_module("starVLA.model.modules.action_model.GR00T_ActionHeader")
    for rel in STARVLA_FILES:
        mod = sys.modules[rel[: -len(".py")].replace("/", ".")]
        assert Path(mod.__file__).resolve() == (root / rel).resolve(), (mod.__file__, rel)
    return head_module


class AttrDict(dict):
    """A dict with attribute access, like the OmegaConf DictConfig starVLA passes around."""

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(name) from e

    def __setattr__(self, name, value):
        self[name] = value


def to_attrdict(value):
    if isinstance(value, dict):
        return AttrDict({k: to_attrdict(v) for k, v in value.items()})
    return value


# ----------------------------------------------------------------------------------------------
# Weights and inputs
# ----------------------------------------------------------------------------------------------


def reinit(head: torch.nn.Module, g: torch.Generator) -> None:
    """Every parameter gets a seeded, non-trivial value."""
    seen = set()
    with torch.no_grad():
        for mname, module in head.named_modules():
            for pname, p in module.named_parameters(recurse=False):
                name = f"{mname}.{pname}" if mname else pname
                randn = torch.randn(p.shape, generator=g, dtype=p.dtype)
                if isinstance(module, torch.nn.LayerNorm):
                    p.copy_(1.0 + 0.1 * randn if pname == "weight" else 0.1 * randn)
                elif isinstance(module, torch.nn.Embedding):
                    p.copy_(0.5 * randn)
                elif pname == "bias":
                    p.copy_(0.1 * randn)
                elif pname == "weight" and p.dim() == 2:
                    p.copy_(randn / p.shape[1] ** 0.5)
                else:
                    raise AssertionError(f"no init rule for {name} {tuple(p.shape)}")
                seen.add(name)
    params = dict(head.named_parameters())
    assert seen == set(params), set(params) ^ seen
    # no buffers: the checkpoint is exactly the parameters
    assert set(head.state_dict()) == set(params), set(head.state_dict()) ^ set(params)


def make_inputs(g: torch.Generator, state_dim: int | None) -> dict[str, torch.Tensor]:
    randn = lambda *shape: torch.randn(*shape, generator=g)
    inputs = {"h_vlm": randn(B, S, VLM_WIDTH)}
    mask = torch.ones(B, S, dtype=torch.int64)
    mask[1, -2:] = 0  # right padding
    mask[2, :3] = 0  # left padding
    inputs["mask"] = mask
    state = randn(B, 6)  # drawn in every case so that the other inputs do not depend on state_dim
    if state_dim is not None:
        inputs["state"] = state
    inputs["actions"] = randn(B, 4, 5)
    inputs["noise"] = randn(B, 4, 5)
    inputs["t"] = torch.tensor(T_VALUES, dtype=torch.float32)
    inputs["a0"] = randn(B, 4, 5)
    return inputs


# ----------------------------------------------------------------------------------------------
# Running the reference's own methods
# ----------------------------------------------------------------------------------------------


class PatchedRandn:
    """Stands in for torch.randn during one call: returns a fixed tensor for the expected shape."""

    def __init__(self, value: torch.Tensor):
        self.value = value
        self.calls = 0
        self.inner = torch.randn

    def __call__(self, *args, **kwargs):
        shape = kwargs.get("size", args[0] if len(args) == 1 else args)
        assert tuple(shape) == tuple(self.value.shape), (shape, self.value.shape)
        assert kwargs.get("dtype", torch.float32) == self.value.dtype
        self.calls += 1
        return self.value.clone()

    def __enter__(self):
        torch.randn = self
        return self

    def __exit__(self, *exc):
        torch.randn = self.inner


def run_forward(head, h_vlm, actions, state, mask_bool, noise, t):
    """head.forward with the noise and the times fixed; returns (loss, velocity)."""
    time_calls = []

    def sample_time(batch_size, device, dtype):
        time_calls.append(batch_size)
        assert batch_size == t.shape[0] and dtype == t.dtype
        return t.clone()

    preds = []
    hook = head.action_decoder.register_forward_hook(lambda m, i, o: preds.append(o.detach().clone()))
    head.sample_time = sample_time  # instance attribute: shadows the method for this call only
    try:
        with PatchedRandn(noise) as randn, torch.no_grad():
            loss = head.forward(h_vlm, actions, state, encoder_attention_mask=mask_bool)
    finally:
        del head.sample_time
        hook.remove()
    assert randn.calls == 1, f"torch.randn called {randn.calls} times"
    assert len(time_calls) == 1, f"sample_time called {len(time_calls)} times"
    assert len(preds) == 1, f"action_decoder called {len(preds)} times"
    velocity = preds[0][:, -head.action_horizon :].contiguous()
    # the loss is the MSE of exactly this prediction against actions - noise
    assert torch.equal(loss, ((velocity - (actions - noise)) ** 2).mean()), "loss does not match velocity"
    return loss.detach(), velocity


def run_sample(head, h_vlm, state, mask_bool, a0):
    with PatchedRandn(a0) as randn:
        sample = head.predict_action(h_vlm, state, encoder_attention_mask=mask_bool)
    assert randn.calls == 1, f"torch.randn called {randn.calls} times"
    return sample.contiguous()


# ----------------------------------------------------------------------------------------------
# One case
# ----------------------------------------------------------------------------------------------


def build_case(ref, index: int, name: str, interleave: bool, affine: bool, state_dim: int | None) -> dict:
    case_dir = OUT_DIR / name
    (case_dir / "checkpoints").mkdir(parents=True)
    run_config = {"framework": {"name": "QwenGR00T", "action_model": action_model_config(interleave, affine, state_dim)}}
    config_text = yaml.safe_dump(run_config, sort_keys=False)
    (case_dir / "config.yaml").write_text(config_text, encoding="utf-8")

    # the head is built from the file's contents
    full_config = to_attrdict(yaml.safe_load(config_text))
    torch.manual_seed(0)  # construction draws random initial values (all overwritten below)
    head = ref.FlowmatchingActionHead(full_config).eval()
    dit = head.model
    assert dit._interleave_self_attention == interleave
    assert dit.inner_dim == DIT_TINY["input_embedding_dim"] == head.input_embedding_dim
    assert (head.state_encoder is not None) == (state_dim is not None)
    for block in dit.transformer_blocks:
        assert type(block.attn1.processor).__name__ == "AttnProcessor2_0", type(block.attn1.processor)
    reinit(head, torch.Generator().manual_seed(1000 + index))

    inputs = make_inputs(torch.Generator().manual_seed(2000 + index), state_dim)
    h_vlm, mask = inputs["h_vlm"], inputs["mask"]
    mask_bool = mask.to(dtype=torch.bool)  # as QwenGR00T passes the backbone mask
    state = inputs["state"].unsqueeze(1) if state_dim is not None else None  # [B, 1, state_dim]
    actions, noise, t, a0 = inputs["actions"], inputs["noise"], inputs["t"], inputs["a0"]

    loss, velocity = run_forward(head, h_vlm, actions, state, mask_bool, noise, t)
    sample = run_sample(head, h_vlm, state, mask_bool, a0)

    # padded VLM positions do not matter ...
    g = torch.Generator().manual_seed(3000 + index)
    perturbed = h_vlm.clone()
    perturbed[mask == 0] += 10.0 * torch.randn(int((mask == 0).sum()), VLM_WIDTH, generator=g)
    _, velocity_p = run_forward(head, perturbed, actions, state, mask_bool, noise, t)
    assert torch.equal(velocity_p, velocity), "padded VLM positions changed the velocity"
    assert torch.equal(run_sample(head, perturbed, state, mask_bool, a0), sample), "padding changed the sample"
    # ... and the mask is what hides them: without it the padded samples change, sample 0 does not
    _, velocity_nomask = run_forward(head, perturbed, actions, state, None, noise, t)
    assert torch.allclose(velocity_nomask[0], velocity[0], atol=1e-6)
    assert not torch.allclose(velocity_nomask[1], velocity[1]) and not torch.allclose(velocity_nomask[2], velocity[2])

    ckpt = {HEAD_PREFIX + k: v.detach().clone().contiguous() for k, v in head.state_dict().items()}
    ckpt[DUMMY_BACKBONE_KEY] = torch.tensor([0.5, -0.5], dtype=torch.float32)
    save_file(ckpt, str(case_dir / "checkpoints" / "steps_0_model.safetensors"))

    io = dict(inputs)
    io.update(velocity=velocity, loss=loss.reshape(()), sample=sample)
    io = {k: v.contiguous() for k, v in io.items()}
    # one metadata entry only: safetensors writes the metadata map in hash order
    save_file(io, str(case_dir / "io.safetensors"), metadata={"starvla_commit": STARVLA_COMMIT})

    sizes = {p.relative_to(case_dir).as_posix(): p.stat().st_size for p in sorted(case_dir.rglob("*")) if p.is_file()}
    print(f"{name}: loss {loss.item():.9g}, files " + ", ".join(f"{k} {v} B" for k, v in sizes.items()))
    return {
        "name": name,
        "loss": loss.item(),
        "ckpt": {k: list(v.shape) for k, v in ckpt.items()},
        "io": {k: (str(v.dtype).removeprefix("torch."), list(v.shape)) for k, v in io.items()},
    }


# ----------------------------------------------------------------------------------------------
# README
# ----------------------------------------------------------------------------------------------

IO_MEANING = {
    "h_vlm": "VLM hidden states (the head's `vl_embs`, cross-attention keys/values), randn",
    "mask": "VLM attention mask, 1 = real token: sample 0 all ones, sample 1 right-padded (last 2 zero), "
    "sample 2 left-padded (first 3 zero); passed to the head as `encoder_attention_mask` "
    "`mask.to(torch.bool)`",
    "state": "proprioceptive state, randn; the head takes it as `[B, 1, state_dim]` (`state.unsqueeze(1)`)",
    "actions": "target action chunk of the training call",
    "noise": "the flow-matching noise of the training call (what the head's `torch.randn` returned)",
    "t": f"the flow-matching times of the training call (what `sample_time` returned): {T_VALUES}",
    "a0": "initial noise of `predict_action` (what its `torch.randn` returned)",
    "velocity": "predicted velocity `action_decoder(DiT(...))[:, -action_horizon:]` of the training call, "
    "i.e. at the noisy trajectory `(1 - t) * noise + t * actions` and time buckets `(t * 1000).long()` "
    "= [0, 1000, 537]",
    "loss": "0-d: `head.forward(h_vlm, actions, state, encoder_attention_mask=mask)` "
    "= mean((velocity - (actions - noise))^2)",
    "sample": "`head.predict_action(h_vlm, state, encoder_attention_mask=mask)`: 4 Euler steps "
    "`a += 0.25 * v(a, bucket)` from `a0`, buckets `int(k / 4 * 1000)` = 0, 250, 500, 750",
}


def readme_section(results: list[dict]) -> str:
    import diffusers
    import safetensors
    import transformers

    first = results[0]
    # the key sets of the other cases, as the README describes them
    keys = {r["name"]: r["ckpt"] for r in results}
    base = keys["interleaved"]
    norm3 = {f"{HEAD_PREFIX}model.transformer_blocks.{i}.norm3.{w}": [16] for i in range(4) for w in ("weight", "bias")}
    cross_kv = {
        f"{HEAD_PREFIX}model.transformer_blocks.{i}.attn1.to_{kv}.{w}": [16, VLM_WIDTH] if w == "weight" else [16]
        for i in (1, 3) for kv in "kv" for w in ("weight", "bias")
    }
    state_keys = {k for k in base if k.startswith(HEAD_PREFIX + "state_encoder.")}
    assert keys["interleaved_affine"] == {**base, **norm3}
    assert keys["all_cross"] == {**base, **cross_kv}
    assert keys["all_cross_affine_nostate"] == {k: v for k, v in {**base, **norm3, **cross_kv}.items() if k not in state_keys}
    lines = [
        README_HEADING,
        "",
        "Generated by `python/goldens/make_dit_goldens.py` (run `.venv-dit-goldens/bin/python "
        "python/goldens/make_dit_goldens.py --starvla DIR` from the repo root, environment in "
        "`python/goldens/requirements-dit.txt`; this section is rewritten by that script, and "
        "`make_goldens.py` rewrites the rest of this file, so rerun this script after it).",
        f"Reference: starVLA commit `{STARVLA_COMMIT}`, its own `FlowmatchingActionHead` "
        "(`starVLA/model/modules/action_model/GR00T_ActionHeader.py` with "
        "`flow_matching_head/cross_attention_dit.py` and `flow_matching_head/action_encoder.py`, "
        "imported unmodified, sha256-checked); "
        f"torch {torch.__version__}, diffusers {diffusers.__version__}, transformers {transformers.__version__}, "
        f"safetensors {safetensors.__version__}, PyYAML {yaml.__version__}. CPU, fp32, eval mode (all "
        "dropout off) for every output.",
        "",
        "Each case directory is laid out like a starVLA run directory:",
        "",
        "- `config.yaml`: `framework: {name: QwenGR00T, action_model: {...}}` with every action_model field "
        "the head reads; the head was built from exactly this file. `action_model_type: DiT-tiny` is "
        f"registered at run time as `DiTConfig['DiT-tiny'] = {DIT_TINY}` (so `input_embedding_dim` = "
        "num_attention_heads * attention_head_dim = 16; it is not in the yaml).",
        "- `checkpoints/steps_0_model.safetensors`: the head's state_dict under the prefix "
        f"`{HEAD_PREFIX}` (as in a QwenGR00T checkpoint), plus one backbone tensor "
        f"`{DUMMY_BACKBONE_KEY}` f32 [2] that a head loader must skip by prefix.",
        "- `io.safetensors`: inputs and outputs (metadata: `starvla_commit`).",
        "",
        "Sizes (all cases): DiT num_attention_heads 2, attention_head_dim 8 (inner width 16), num_layers 4, "
        f"output_dim 24, cross_attention_dim {VLM_WIDTH} (the VLM width), dropout 0.2, final_dropout true, "
        "norm_type ada_norm, positional_embeddings null, activation gelu-approximate (the DiT default); "
        "head action_dim 5, state_dim 6 (null in case 4), hidden_size 12, action_horizon 4, "
        "num_target_vision_tokens 3, max_seq_len 16, add_pos_embed true, num_inference_timesteps 4, "
        "num_timestep_buckets 1000, noise_beta_alpha 1.5, noise_beta_beta 1.0, noise_s 0.999, "
        f"repeated_diffusion_steps 1. Batch B = {B}, VLM sequence S = {S}.",
        "Weights: every parameter re-initialised (seeded per case): weights randn/sqrt(fan_in), biases "
        "0.1*randn, LayerNorm weights 1+0.1*randn and biases 0.1*randn, embeddings (future_tokens, "
        "position_embedding) 0.5*randn.",
        "",
        "Cases:",
        "",
        "- `interleaved`: interleave_self_attention true (blocks 1 and 3 self-attention, 0 and 2 cross), "
        "norm_elementwise_affine false (QwenGR00T's defaults), state_dim 6.",
        "- `interleaved_affine`: interleave true, norm_elementwise_affine true (adds `norm3.weight`/`.bias` "
        "to every block; `norm1` inside AdaLayerNorm and `norm_out` never have affine parameters), state_dim 6.",
        "- `all_cross`: interleave false (every block cross-attends), affine false, state_dim 6.",
        "- `all_cross_affine_nostate`: interleave false, affine true, state_dim null (no `state_encoder`, "
        "no `state` input; the DiT sequence is future tokens + actions).",
        "",
        "`io.safetensors` tensors (shapes of the cases with state):",
        "",
        "| tensor | dtype | shape | meaning |",
        "| --- | --- | --- | --- |",
    ]
    for k, (dt, shape) in first["io"].items():
        lines.append(f"| `{k}` | {dt} | {shape} | {IO_MEANING[k]} |")
    lines += [
        "",
        "The script also checks that perturbing `h_vlm` at mask == 0 positions leaves `velocity` and "
        "`sample` bit-identical (and that without the mask they change); nothing is recorded for it.",
        "",
        f"Checkpoint keys of `{first['name']}` (shape):",
        "",
    ]
    lines += [f"    {k} {shape}" for k, shape in first["ckpt"].items()]
    lines += [
        "",
        "The other cases: `interleaved_affine` adds `action_model.model.transformer_blocks.{0..3}.norm3.{weight,bias}` [16]; "
        f"`all_cross` has `to_k`/`to_v` weights [16, {VLM_WIDTH}] in every block (blocks 1 and 3 [16, 16] when interleaved); `all_cross_affine_nostate` has both "
        "and no `action_model.state_encoder.*`.",
        "",
        "Losses: " + ", ".join(f"`{r['name']}` {r['loss']:.9g}" for r in results) + ".",
        "",
    ]
    return "\n".join(lines)


def write_readme(section: str) -> None:
    text = README.read_text(encoding="utf-8")
    at = text.find(README_HEADING)
    if at >= 0:
        text = text[:at]
    text = text.rstrip("\n") + "\n\n" + section
    README.write_text(text, encoding="utf-8")


# ----------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--starvla", required=True, type=Path, help=f"starVLA checkout at {STARVLA_COMMIT[:7]}")
    args = parser.parse_args()
    root = args.starvla.resolve()
    verify_checkout(root)

    import diffusers
    import safetensors
    import transformers

    for mod, name in [(torch, "torch"), (transformers, "transformers"), (diffusers, "diffusers"),
                      (safetensors, "safetensors"), (yaml, "yaml")]:
        if mod.__version__.split("+")[0] != PINNED[name]:
            print(f"warning: {name} {mod.__version__}, requirements-dit.txt pins {PINNED[name]}", file=sys.stderr)

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    ref = import_reference(root)
    ref.DiTConfig["DiT-tiny"] = dict(DIT_TINY)

    if OUT_DIR.exists():
        shutil.rmtree(OUT_DIR)
    OUT_DIR.mkdir(parents=True)
    results = [build_case(ref, i, *case) for i, case in enumerate(CASES)]
    write_readme(readme_section(results))
    total = sum(p.stat().st_size for p in OUT_DIR.rglob("*") if p.is_file())
    print(f"fixtures written to {OUT_DIR.relative_to(REPO)}, {total / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
