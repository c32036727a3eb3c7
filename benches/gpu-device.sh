#!/usr/bin/env bash
# benches/gpu-device.sh: build, test and benchmark the GPU path on a real
# GPU in one command (issue 11). Meant for a fresh Linux machine with an
# NVIDIA GPU, its Vulkan driver and a Rust toolchain; aimed at under
# 5 minutes there (most of it the release build).
#
#   benches/gpu-device.sh            # results under target/gpu-device/
#
# Honest status: this script was written in a session that had no GPU, only
# Mesa lavapipe (software Vulkan). It has been dry-run on lavapipe
# (AUTOGRASP_ADAPTER=llvmpipe CARGO_PROFILE=dev, see below) but has NEVER
# run on an NVIDIA GPU, so neither its timing budget nor any H100 figure has
# been measured. The lavapipe figures it prints are only a trend.
#
# Steps (each logged with a timestamp; the first failure stops the script):
# 1. `autograsp devices`-style adapter listing and `vulkaninfo --summary`
#    (when installed), so the log shows which adapter ran;
# 2. build the binary and the GPU test binaries in one profile (shared
#    dependencies, built once);
# 3. the GPU tests with AUTOGRASP_REQUIRE_GPU=1 (a missing adapter fails
#    instead of skipping): the kernels' naga reflection, every kernel
#    against its CPU reference (tests/gpu_ops.rs), the whole decoder
#    against the PyTorch fixtures and the CPU path (tests/gpu_decoder.rs),
#    one test at a time;
# 4. `autograsp bench --device gpu --config paper --per-kernel --json`
#    (falls back to the text report while the binary has no --json).
#
# Environment:
#   AUTOGRASP_ADAPTER  adapter name substring (default "nvidia": the script
#                      refuses to measure lavapipe by accident; set it to
#                      "llvmpipe" for a dry run without a GPU)
#   CARGO_PROFILE      cargo profile (default release)
#   BENCH_STEPS        measured bench steps (default 200)
#   OUT_DIR            where logs and results go (default target/gpu-device)
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

export WGPU_BACKEND="${WGPU_BACKEND:-vulkan}"
export AUTOGRASP_ADAPTER="${AUTOGRASP_ADAPTER:-nvidia}"
export AUTOGRASP_REQUIRE_GPU=1
# Mesa's Vulkan loader warns without a runtime dir (CI sets one too).
if [[ -z "${XDG_RUNTIME_DIR:-}" ]]; then
    export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/autograsp-xdg-$UID"
    mkdir -p "$XDG_RUNTIME_DIR"
    chmod 700 "$XDG_RUNTIME_DIR"
fi
profile="${CARGO_PROFILE:-release}"
steps="${BENCH_STEPS:-200}"
out="${OUT_DIR:-target/gpu-device}"
case "$profile" in
    dev) bin_dir=target/debug ;;
    *) bin_dir="target/$profile" ;;
esac
mkdir -p "$out"
started=$(date +%s)

log() {
    printf '[gpu-device %s +%ss] %s\n' "$(date -u +%H:%M:%S)" "$(($(date +%s) - started))" "$*" >&2
}

log "adapter filter AUTOGRASP_ADAPTER=$AUTOGRASP_ADAPTER, profile $profile, results in $out"
# tests/gpu_decoder.rs reads the PyTorch fixtures from ../shared/fixtures.
if [[ ! -f ../shared/fixtures/tiny/case.safetensors ]]; then
    log "missing ../shared/fixtures (tiny, paper256): copy the shared folder next to the repository first"
    exit 2
fi
if command -v vulkaninfo >/dev/null 2>&1; then
    vulkaninfo --summary >"$out/vulkaninfo.txt" 2>&1 || log "vulkaninfo failed (see $out/vulkaninfo.txt)"
    grep -E 'deviceName|driverName|apiVersion' "$out/vulkaninfo.txt" >&2 || true
else
    log "vulkaninfo not installed; the adapter listing below is the record"
fi
if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv >"$out/nvidia-smi.csv" 2>&1 || true
fi

log "building (profile $profile)"
cargo build --profile "$profile" --bin autograsp
cargo test --profile "$profile" --no-run -p autograsp-kernels --test reflect
cargo test --profile "$profile" --no-run --test gpu_ops --test gpu_decoder

log "adapters"
"$bin_dir/autograsp" devices | tee "$out/devices.txt"

log "GPU tests (one at a time)"
cargo test --profile "$profile" -p autograsp-kernels --test reflect 2>&1 | tee "$out/test-kernels.log"
cargo test --profile "$profile" --test gpu_ops -- --test-threads=1 2>&1 | tee "$out/test-gpu-ops.log"
cargo test --profile "$profile" --test gpu_decoder -- --test-threads=1 2>&1 | tee "$out/test-gpu-decoder.log"

log "bench: paper model, $steps steps"
bench=("$bin_dir/autograsp" bench --device gpu --config paper --per-kernel --steps "$steps")
if "$bin_dir/autograsp" bench --help | grep -q -- '--json'; then
    "${bench[@]}" --json >"$out/bench.json"
    cat "$out/bench.json"
else
    log "this autograsp has no bench --json yet: text report instead"
    "${bench[@]}" 2>&1 | tee "$out/bench.txt"
fi
log "done in $(($(date +%s) - started)) s"
