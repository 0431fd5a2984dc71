#!/usr/bin/env bash
# One run that shows what dualcot does on a GPU machine (torch 2.11 + CUDA, no Rust needed):
# the binary built elsewhere, run against the machine's own libtorch.
#
#   1. CUDA vs CPU parity of the policy's training forward and gradients (tiny checkpoints in
#      fixtures/, f32 and bf16)                               bench device-parity
#   2. Table 3 latency: non-CoT / AR-CoT / parallel CoT on Qwen3-VL-4B in bf16
#                                                            bench latency
#   3. one bf16-mixed + activation-checkpointing training step of the full Qwen3-VL-4B policy
#      (DiT-B, LIBERO input: two 224x224 frames, a 7-step window) at the largest micro-batch
#      its memory plan fits (freezing the vision tower when even one sample does not), with
#      the peak device memory beside the plan                 train --plan, bench train
#   4. the policy server under concurrent clients            bench serve
#   5. two data-parallel ranks under torchrun (NCCL on two GPUs, Gloo with --device cpu)
#      against one process splitting the same batches; with two GPUs, samples/s of 1 and 2
#      ranks                                                   train, bench train --nproc
#
# It writes gpu-check.json and gpu-check.md under --out (default $OUT, else ./gpu-check).
# `--device cpu --quick` runs the same steps on small presets on a CPU (what CI runs).
#
#   scripts/gpu-check.sh [--device cuda|cpu] [--quick] [--bin PATH] [--out DIR]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
device=cuda
quick=0
bin="$root/target/release/dualcot"
out="${OUT:-$root/gpu-check}"
while (($#)); do
  case "$1" in
    --device) device="$2"; shift 2 ;;
    --quick) quick=1; shift ;;
    --bin) bin="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    *) echo "gpu-check: unknown argument $1" >&2; exit 2 ;;
  esac
done
[[ -x "$bin" ]] || { echo "gpu-check: no dualcot binary at $bin (build with ./x cargo build --release)" >&2; exit 1; }
# The binary links the system's FFmpeg libraries (in-process video decoding); a bare machine may
# lack them. Say which, before anything runs.
missing="$(LD_LIBRARY_PATH="${LD_LIBRARY_PATH:-}" ldd "$bin" 2>/dev/null | awk '/not found/ {print $1}' | grep -v -e '^libtorch' -e '^libc10' || true)"
if [[ -n "$missing" ]]; then
  echo "gpu-check: $bin needs shared libraries this machine lacks: $(echo $missing)" >&2
  echo "  (Debian 12: libavformat59 libavcodec59 libavutil57 libswscale6 and their dependencies;" >&2
  echo "   without network, 'apt-get download' them elsewhere and 'dpkg -x' each .deb here)" >&2
  exit 1
fi
mkdir -p "$out"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

# The binary's RUNPATH names the build machine's torch; this machine's comes first.
python="${DUALCOT_PYTHON:-}"
for p in /opt/torch/.venv/bin/python "$root/.venv/bin/python" python3; do
  [[ -n "$python" ]] && break
  if command -v "$p" >/dev/null && "$p" -c 'import importlib.util as u; assert u.find_spec("torch")' 2>/dev/null; then
    python="$p"
  fi
done
[[ -n "$python" ]] || { echo "gpu-check: no Python with torch found (set DUALCOT_PYTHON)" >&2; exit 1; }
torch_lib="$("$python" -c 'import importlib.util, os; print(os.path.join(os.path.dirname(importlib.util.find_spec("torch").origin), "lib"))')"
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

if ((quick)); then
  latency_preset=small; train_preset=demo; dit=tiny; res=64; runs=2; serve_requests=5; threads=2
else
  latency_preset=qwen3vl-4b; train_preset=qwen3vl-4b; dit=dit-b; res=224; runs=20; serve_requests=30; threads=8
fi

# the JSON object a command printed last
last_json() { grep '^{' "$1" | tail -1; }

step() { echo "== $*" >&2; }

step "doctor"
"$bin" doctor >"$work/doctor.txt" 2>&1 || true

step "device parity ($device vs CPU)"
"$bin" bench device-parity --device "$device" --json | tee "$work/parity.txt" >&2
parity="$(last_json "$work/parity.txt")"

step "latency ($latency_preset, bf16)"
"$bin" bench latency --preset "$latency_preset" --device "$device" --dtype bf16 --runs "$runs" \
  --warmup 2 --json | tee "$work/latency.txt" >&2
latency="$(last_json "$work/latency.txt")"

# the training step's config: the LIBERO input on the embedded benchmark's recording
cfg=configs/sim_tiny.toml
sets=(--set "model.vlm_preset=$train_preset" --set "model.dit=$dit" --set model.horizon=7
      --set optim.precision=bf16-mixed --set model.activation_checkpointing=layers)
memory_bytes=""
if [[ "$device" == cuda* ]] && command -v nvidia-smi >/dev/null; then
  memory_bytes=$(( $(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1) * 1024 * 1024 ))
fi
plan_args=(train --config "$cfg" --plan --json --frame "${res}x${res}" "${sets[@]}")
[[ -n "$memory_bytes" ]] && plan_args+=(--memory "$memory_bytes")
step "memory plan"
"$bin" "${plan_args[@]}" --set optim.batch_size=1 | tee "$work/plan.txt" >&2
plan="$(last_json "$work/plan.txt")"
max_batch=$(echo "$plan" | "$python" -c 'import json,sys; b=json.load(sys.stdin)["max_batch"]; print(-1 if b is None else b)')
frozen=false
if ((max_batch == 0)); then
  step "one sample does not fit: planning with the vision tower frozen"
  "$bin" "${plan_args[@]}" --set optim.batch_size=1 --set model.freeze_vision_tower=true | tee "$work/plan.txt" >&2
  plan="$(last_json "$work/plan.txt")"
  max_batch=$(echo "$plan" | "$python" -c 'import json,sys; b=json.load(sys.stdin)["max_batch"]; print(-1 if b is None else b)')
  frozen=true
fi
batch=2
((max_batch >= 0 && max_batch < batch)) && batch=$max_batch
((max_batch > 8)) && batch=8
((batch >= 1)) || { echo "gpu-check: the plan fits no sample even with the tower frozen" >&2; batch=1; }

step "training step ($train_preset, bf16-mixed, checkpointing, batch $batch)"
peak_file="$work/peak_mib"
echo 0 >"$peak_file"
poller=""
if [[ -n "$memory_bytes" ]]; then
  # the process's device memory (CUDA context and the caching allocator's reserve included)
  ( peak=0; while sleep 0.2; do
      used=$(nvidia-smi --query-compute-apps=used_memory --format=csv,noheader,nounits 2>/dev/null | sort -n | tail -1)
      [[ -n "$used" && "$used" -gt "$peak" ]] && peak=$used && echo "$peak" >"$peak_file"
    done ) &
  poller=$!
fi
"$bin" bench train --config "$cfg" --vlm-preset "$train_preset" --precision bf16-mixed \
  --activation-checkpointing layers --steps 1 --warmup 1 --batch-size "$batch" --res "$res" \
  --device "$device" --threads "$threads" --set "model.dit=$dit" --set model.horizon=7 \
  --set "model.freeze_vision_tower=$frozen" --json | tee "$work/train.txt" >&2
[[ -n "$poller" ]] && kill "$poller" 2>/dev/null || true
train="$(last_json "$work/train.txt")"
device_peak=$(( $(cat "$peak_file") * 1024 * 1024 ))

step "serving (a tiny checkpoint trained here)"
"$bin" sim record --out "$work/demos" --suite goal --episodes-per-task 1 --resolution 64 >/dev/null
"$bin" train --config "$cfg" --device "$device" --quiet --set "data.dataset=$work/demos" \
  --set "output.dir=$work/ckpt" --set optim.steps=4 --set model.aux_pretrain_steps=4 >/dev/null
"$bin" bench serve --checkpoint "$work/ckpt" --device "$device" --clients 1,4 \
  --requests "$serve_requests" --repeats 1 --warmup 1 --json | tee "$work/serve.txt" >&2
serve="$(last_json "$work/serve.txt")"

gpus=0
if [[ "$device" == cuda* ]] && command -v nvidia-smi >/dev/null; then
  gpus=$(nvidia-smi -L | wc -l)
fi
ranks='{"run": false, "why": "needs two GPUs"}'
if [[ "$device" == cpu || $gpus -ge 2 ]]; then
  backend=$([[ "$device" == cpu ]] && echo gloo || echo nccl)
  step "2 data-parallel ranks ($backend) against one process"
  rank_sets=(--config "$cfg" --device "$device" --quiet --set "data.dataset=$work/demos"
             --set optim.steps=3 --set optim.batch_size=4 --set optim.warmup_steps=1
             --set model.aux_pretrain_steps=4 --set output.log_every=1)
  "$bin" train "${rank_sets[@]}" --set "output.dir=$work/one" --set optim.data_parallel=2 >/dev/null
  "$python" -m torch.distributed.run --nproc-per-node 2 --no-python "$bin" train \
    "${rank_sets[@]}" --set "output.dir=$work/two" >/dev/null
  scaling='null'
  if ((gpus >= 2)); then
    "$bin" bench train --config "$cfg" --nproc 1,2 --device "$device" --steps 20 --warmup 3 \
      --batch-size 8 --json | tee "$work/ranks.txt" >&2
    scaling="$(last_json "$work/ranks.txt")"
  fi
  ranks=$(ONE="$work/one/metrics.jsonl" TWO="$work/two/metrics.jsonl" BACKEND="$backend" \
    SCALING="$scaling" "$python" -c '
import json, os
read = lambda p: {r["step"]: r["loss"] for r in map(json.loads, open(p))}
a, b = read(os.environ["ONE"]), read(os.environ["TWO"])
print(json.dumps({"run": True, "backend": os.environ["BACKEND"], "steps": sorted(a),
                  "loss_max_abs_diff": max(abs(a[k] - b[k]) for k in a),
                  "scaling": json.loads(os.environ["SCALING"])}))')
  echo "$ranks" >&2
fi

step "report"
PARITY="$parity" LATENCY="$latency" PLAN="$plan" TRAIN="$train" SERVE="$serve" RANKS="$ranks" \
DEVICE="$device" BATCH="$batch" FROZEN="$frozen" DEVICE_PEAK="$device_peak" \
COMMIT="$(git rev-parse --short HEAD 2>/dev/null || echo unknown)" DOCTOR="$(head -20 "$work/doctor.txt")" \
"$python" - "$out" <<'EOF'
import datetime, json, os, sys
out = sys.argv[1]
env = os.environ
report = {
    "date": datetime.date.today().isoformat(),
    "commit": env["COMMIT"],
    "device": env["DEVICE"],
    "doctor": env["DOCTOR"],
    "parity": json.loads(env["PARITY"]),
    "latency": json.loads(env["LATENCY"]),
    "plan": json.loads(env["PLAN"]),
    "train": json.loads(env["TRAIN"]),
    "train_batch": int(env["BATCH"]),
    "vision_tower_frozen": env["FROZEN"] == "true",
    "device_peak_bytes": int(env["DEVICE_PEAK"]) or None,
    "serve": json.loads(env["SERVE"]),
    "ranks": json.loads(env["RANKS"]),
}
with open(os.path.join(out, "gpu-check.json"), "w") as f:
    json.dump(report, f, indent=2)
gib = lambda b: f"{b / 2**30:.2f} GiB" if b else "-"
lines = [f"# gpu-check {report['date']} ({report['commit']}), device {report['device']}", "",
         "## CUDA vs CPU parity (tiny policy, training forward + backward)", "",
         "| dtype | loss rel. diff | max grad rel. diff | worst parameter |", "|---|---|---|---|"]
for p in report["parity"]["parity"]:
    lines.append(f"| {p['dtype']} | {p['loss_rel_diff']:.2e} | {p['grad_max_rel_diff']:.2e} | {p['worst_parameter']} |")
lines += ["", "## Latency (bf16)", "", "```", json.dumps(report["latency"], indent=1)[:4000], "```", ""]
t = report["train"]["settings"][0]
lines += ["## Training step", "",
          f"preset {t['preset']}, bf16-mixed, checkpointing layers, micro-batch {report['train_batch']}"
          f"{', vision tower frozen' if report['vision_tower_frozen'] else ''}: {t['ms_per_step']:.1f} ms/step, "
          f"{t['samples_per_s']:.2f} samples/s", "",
          f"- plan (batch 1): {gib(report['plan']['total_bytes'])}, largest micro-batch {report['plan']['max_batch']}",
          f"- device peak (NVML, context included): {gib(report['device_peak_bytes'] or 0)}",
          f"- host peak RSS: {gib(t['peak_bytes'])}", "",
          "## Serving", "", "```", json.dumps(report["serve"], indent=1)[:3000], "```", "",
          "## Data-parallel ranks", ""]
r = report["ranks"]
if r["run"]:
    lines.append(f"2 ranks ({r['backend']}) against one process over the same micro-batches, "
                 f"steps {r['steps']}: loss max |Δ| {r['loss_max_abs_diff']:.2e}")
    if r["scaling"]:
        lines += ["", "```", json.dumps(r["scaling"], indent=1)[:3000], "```"]
else:
    lines.append(f"not run: {r['why']}")
with open(os.path.join(out, "gpu-check.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
print(os.path.join(out, "gpu-check.md"))
EOF
