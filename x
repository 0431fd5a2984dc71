#!/usr/bin/env bash
# dualcot's launcher: finds (or installs) libtorch and runs cargo with the environment tch needs,
# so nobody sets LD_LIBRARY_PATH by hand.
#
#   ./x demo            end-to-end run on the embedded default (installs what is missing)
#   ./x test            fmt check, clippy, and the whole test suite in release mode
#   ./x run -- ARGS     run the `dualcot` binary (release) with ARGS
#   ./x cargo ARGS      any cargo command with the libtorch environment set
#   ./x env             print the exports, for `eval "$(./x env)"`
#
# libtorch comes from PyPI torch==2.11.0 in the project venv `.venv` (created on first use), or
# from a Python that already has torch 2.11: DUALCOT_PYTHON=/path/to/python ./x test
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
torch_version="2.11.0"

# torch's version (without any +local suffix) and its lib directory, one a line, read from the
# installed distribution's metadata and import spec: importing torch only to ask would print its
# "Failed to initialize NumPy" warning in a venv without numpy. Nothing printed when the Python
# has no torch; Python's own errors (a missing interpreter) still reach stderr.
torch_query() {
  "$1" -c '
import importlib.metadata, importlib.util, os
try:
    version = importlib.metadata.version("torch")
except importlib.metadata.PackageNotFoundError:
    raise SystemExit(0)
spec = importlib.util.find_spec("torch")
print(version.split("+")[0])
print(os.path.join(os.path.dirname(spec.origin), "lib") if spec and spec.origin else "")
'
}

torch_version_of() {
  torch_query "$1" | sed -n 1p
}

python_with_torch() {
  if [[ -n "${DUALCOT_PYTHON:-}" ]]; then
    echo "$DUALCOT_PYTHON"
    return
  fi
  local venv="$root/.venv"
  local found=""
  [[ -x "$venv/bin/python" ]] && found="$(torch_version_of "$venv/bin/python")"
  if [[ "$found" != "$torch_version" ]]; then
    echo "x: installing torch==$torch_version into $venv (one time, ~4.6 GB)" >&2
    # pip needs the installed size plus room to unpack the wheels; say so before it fails half-way.
    local free_gb
    free_gb=$(df -Pk "$root" | awk 'NR == 2 { printf "%d", $4 / 1048576 }')
    if ((free_gb < 6)); then
      echo "x: only ${free_gb} GB free on the disk holding $root; installing torch needs about 6 GB" >&2
      exit 1
    fi
    python3 -m venv "$venv"
    # No pip cache: it would keep a second copy of the ~3 GB of wheels.
    "$venv/bin/python" -m pip install -q --no-cache-dir --disable-pip-version-check "torch==$torch_version" >&2
  fi
  echo "$venv/bin/python"
}

# Video: the data crate decodes in process through FFmpeg's libraries (ffmpeg-next, whose
# bindings are generated with libclang at build time) and encodes with the FFmpeg command-line
# tools.
ffmpeg_ready() {
  command -v ffmpeg >/dev/null && command -v ffprobe >/dev/null &&
    pkg-config --exists libavformat libavcodec libavutil libswscale 2>/dev/null &&
    compgen -G "/usr/lib/llvm-*/lib/libclang*.so*" >/dev/null
}

ensure_ffmpeg() {
  ffmpeg_ready && return
  local pkgs=(ffmpeg pkg-config libavformat-dev libavcodec-dev libavutil-dev libswscale-dev clang libclang-dev)
  if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
    echo "x: installing FFmpeg, its development libraries and clang (apt: ${pkgs[*]})" >&2
    (apt-get install -y -q --no-install-recommends "${pkgs[@]}" >/dev/null 2>&1 ||
      { apt-get update -q >/dev/null && apt-get install -y -q --no-install-recommends "${pkgs[@]}" >/dev/null; }) >&2
  else
    echo "x: FFmpeg's tools and development libraries or libclang are missing; install them (e.g. sudo apt-get install ${pkgs[*]})" >&2
  fi
}

# The NCCL process group (crates/dist) compiles against CUDA headers the torch wheel does not
# ship; two header-only wheels (~3 MB) supply them. Only for a CUDA libtorch, and installed only
# into the project venv: with another Python, dist builds without NCCL and this says so.
ensure_nccl_headers() {
  local py="$1" torch_lib="$2"
  [[ -f "$torch_lib/libtorch_cuda.so" ]] || return 0
  local cuda="$torch_lib/../../nvidia/cu13/include"
  [[ -f "$cuda/crt/host_config.h" && -d "$cuda/cccl/nv" ]] && return 0
  local wheels=("nvidia-cuda-crt==13.0.88" "nvidia-cuda-cccl==13.0.85")
  if [[ "$py" == "$root/.venv/bin/python" ]]; then
    echo "x: installing the CUDA headers NCCL's process group compiles against (${wheels[*]})" >&2
    "$py" -m pip install -q --no-cache-dir --disable-pip-version-check --no-deps "${wheels[@]}" >&2
  else
    echo "x: $py lacks the CUDA headers for NCCL; dualcot builds without it (pip install ${wheels[*]})" >&2
  fi
}

setup_env() {
  ensure_ffmpeg
  local py
  py="$(python_with_torch)"
  local info found torch_lib
  info="$(torch_query "$py" || true)"
  found="$(sed -n 1p <<<"$info")"
  torch_lib="$(sed -n 2p <<<"$info")"
  if [[ "$found" != "$torch_version" ]]; then
    echo "x: $py has torch '${found:-none}', dualcot's tch 0.24 needs torch $torch_version" >&2
    exit 1
  fi
  if [[ ! -d "$torch_lib" ]]; then
    echo "x: $py has torch $found but its library directory '${torch_lib}' does not exist" >&2
    exit 1
  fi
  ensure_nccl_headers "$py" "$torch_lib"
  export LIBTORCH_USE_PYTORCH=1
  export PYTHON_SYS_EXECUTABLE="$py"
  export PATH="$(dirname "$py"):$PATH"
  export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  export DUALCOT_PYTHON="$py"
}

cmd="${1:-help}"
shift || true
case "$cmd" in
  test)
    setup_env
    cd "$root"
    cargo fmt --all -- --check
    cargo clippy --release --workspace --all-targets -- -D warnings
    cargo test --release --workspace "$@"
    ;;
  demo)
    setup_env
    cd "$root"
    cargo run --release -p cli --bin dualcot -- demo "$@"
    ;;
  run)
    setup_env
    cd "$root"
    [[ "${1:-}" == "--" ]] && shift
    cargo run --release -q -p cli --bin dualcot -- "$@"
    ;;
  cargo)
    setup_env
    cd "$root"
    cargo "$@"
    ;;
  env)
    setup_env
    printf 'export LIBTORCH_USE_PYTORCH=1 PYTHON_SYS_EXECUTABLE=%q LD_LIBRARY_PATH=%q\n' "$PYTHON_SYS_EXECUTABLE" "$LD_LIBRARY_PATH"
    ;;
  *)
    sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
    [[ "$cmd" == help ]] || exit 2
    ;;
esac
