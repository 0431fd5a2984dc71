#!/usr/bin/env bash
# The first checks on a GPU machine that has torch 2.11 + CUDA but no Rust: the `dualcot` binary
# built elsewhere (`./x cargo build --release -p cli`), run against this machine's own torch.
#
#   scripts/gpu_check.sh [path/to/dualcot]      writes its outputs under $OUT (default ./gpu-check)
#
# 1. `dualcot doctor`: the libtorch loaded, the CUDA backend linked, the devices, cuDNN, NCCL.
# 2. The tiny Qwen3-VL fixture forward on cuda (exercises the CUDA kernels and the transfers).
# 3. The paper's Table 3 layout (`bench latency`) on cuda in bf16, tiny and qwen3vl-4b shapes.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bin="${1:-target/release/dualcot}"
out="${OUT:-gpu-check}"
mkdir -p "$out"
py="${PYTHON:-python3}"
lib="$("$py" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
# this machine's torch first; the binary's RUNPATH (the build machine's) is searched after it
export LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

"$bin" doctor | tee "$out/doctor.txt"
"$bin" doctor --json >"$out/doctor.json"
"$py" - "$out/doctor.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
if not d["cuda_backend_linked"] or not d["cuda_devices"]:
    sys.exit("doctor: CUDA backend not linked or no device; stopping before the GPU runs")
PY

"$bin" vlm-forward --model fixtures/qwen3vl_tiny --image fixtures/images/forward_64x96.png \
  --prompt "pick up the red block" --device cuda --out "$out/forward_cuda.safetensors" |
  tee "$out/vlm_forward.txt"
for preset in tiny qwen3vl-4b; do
  "$bin" bench latency --preset "$preset" --device cuda --dtype bf16 --runs 20 --json |
    tee "$out/latency_$preset.txt"
done
