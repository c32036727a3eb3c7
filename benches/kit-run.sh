#!/usr/bin/env bash
# run.sh of the autograsp GPU device kit (built by benches/gpu-kit.sh):
# tests and benchmarks the GPU path on this machine with what the kit
# carries. Needs bash, tar, gzip and coreutils; no toolchain, no network.
#
#   ./run.sh                  # results in ./results/ beside this script
#   OUT=/somewhere ./run.sh   # results in /somewhere/
#
# Steps (each one's exit code and seconds go to results/steps.tsv; a
# failing step does not stop the ones after it; the whole run is bounded
# to under 5 minutes by per-step time limits):
#   env          the machine, nvidia-smi and vulkaninfo where installed,
#                and which Vulkan driver (ICD) and loader are used
#   devices      autograsp devices
#   verify       autograsp verify --device gpu (paper-size random model)
#   explain      autograsp bench --device gpu --explain: the cost model of
#                the plan this adapter gets; explain_h100 the same on the
#                H100 model's figures (--explain=h100)
#   bench        autograsp bench --device gpu --config paper --per-kernel --json
#   bench_portable  the same with AUTOGRASP_GPU_PLAN=portable (the plan of
#                before the discrete plan), for a same-machine ratio
#   gpu_ops      every kernel against its CPU reference (tests/gpu_ops.rs)
#   gpu_decoder  the whole decoder against the PyTorch fixtures and the CPU
#                (tests/gpu_decoder.rs); both with AUTOGRASP_REQUIRE_GPU=1
#
# The Vulkan driver: VK_DRIVER_FILES / VK_ICD_FILENAMES when set; else the
# ICD manifests in the standard folders; else, where NVIDIA's
# libGLX_nvidia.so.0 is installed without a manifest (a container with the
# driver mounted), one written for it. The Vulkan loader: the system's
# libvulkan.so.1, or the kit's where there is none
# (AUTOGRASP_KIT_LOADER=bundled|system forces one).
#
# Environment passed through: AUTOGRASP_ADAPTER (adapter name substring),
# AUTOGRASP_FORCE_F32, AUTOGRASP_GPU_PLAN, WGPU_BACKEND (default vulkan).
# KIT_TIME_SCALE multiplies every step's time limit (default 1);
# KIT_BENCH_STEPS and KIT_BENCH_WARMUP set the bench's measured and
# warm-up steps (default 100 and 3);
# KIT_GPU_OPS_TESTS / KIT_GPU_DECODER_TESTS, when set, are libtest name
# filters (space-separated) for a quicker run of part of each test binary
# (CI on lavapipe; on a GPU run them all); KIT_ONLY, when set, names the
# steps to run (e.g. `env devices`), the others are left out.
set -u

kit=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
res=${OUT:-$kit/results}
mkdir -p "$res" || {
    echo "run.sh: cannot create $res" >&2
    exit 2
}
res=$(cd "$res" && pwd)
started=$(date +%s)
log() { printf '[kit %s +%ss] %s\n' "$(date -u +%H:%M:%S)" "$(($(date +%s) - started))" "$*" | tee -a "$res/run.log" >&2; }
: >"$res/run.log"
printf 'step\texit\tseconds\n' >"$res/steps.tsv"

# Unpack once into the kit folder (or a temporary one where the kit is
# read-only).
work=$kit/unpacked
if ! { [[ -f "$work/.complete" ]] || { mkdir -p "$work" 2>/dev/null && [[ -w "$work" ]]; }; }; then
    work=$(mktemp -d "${TMPDIR:-/tmp}/autograsp-kit.XXXXXX")
fi
if [[ ! -f "$work/.complete" ]]; then
    if gzip -dc "$kit/payload.tar.gz" | tar -C "$work" -xf -; then
        touch "$work/.complete"
    else
        log "unpacking $kit/payload.tar.gz into $work failed"
        exit 2
    fi
fi
bin=$work/bin
export AUTOGRASP_FIXTURES=$work/fixtures
export AUTOGRASP_BIN=$bin/autograsp
export AUTOGRASP_REQUIRE_GPU=1
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
export RUST_BACKTRACE=1
if [[ -z "${XDG_RUNTIME_DIR:-}" ]]; then
    XDG_RUNTIME_DIR=$(mktemp -d "${TMPDIR:-/tmp}/autograsp-xdg.XXXXXX")
    export XDG_RUNTIME_DIR
fi
scale=${KIT_TIME_SCALE:-1}

# ---------------------------------------------------------------- driver
icd_dirs=(/etc/vulkan/icd.d /usr/local/share/vulkan/icd.d /usr/share/vulkan/icd.d /usr/local/etc/vulkan/icd.d)
find_lib() {
    local name=$1 d
    ldconfig -p 2>/dev/null | awk -v n="$name" '$1 == n && /x86-64/ { print $NF; exit }' | grep . && return 0
    for d in /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/lib /usr/local/nvidia/lib64 /usr/local/nvidia/lib \
        /usr/lib/nvidia /usr/local/lib /lib/x86_64-linux-gnu /lib64; do
        [[ -e "$d/$name" ]] && {
            echo "$d/$name"
            return 0
        }
    done
    return 1
}
icd_note=
if [[ -n "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" ]]; then
    icd_note="from the environment: VK_DRIVER_FILES=${VK_DRIVER_FILES:-} VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-}"
else
    manifests=()
    for d in "${icd_dirs[@]}"; do
        for f in "$d"/*.json; do
            [[ -f "$f" ]] && manifests+=("$f")
        done
    done
    have_nvidia_manifest=
    for f in "${manifests[@]}"; do
        grep -qi nvidia "$f" && have_nvidia_manifest=$f
    done
    glx=$(find_lib libGLX_nvidia.so.0 || true)
    if [[ -z "$have_nvidia_manifest" && -n "$glx" ]]; then
        mkdir -p "$work/icd"
        printf '{\n    "file_format_version": "1.0.1",\n    "ICD": {\n        "library_path": "%s",\n        "api_version": "1.3.0"\n    }\n}\n' \
            "$glx" >"$work/icd/nvidia_icd.json"
        export VK_DRIVER_FILES=$work/icd/nvidia_icd.json
        export VK_ICD_FILENAMES=$VK_DRIVER_FILES
        icd_note="written for $glx: $VK_DRIVER_FILES (other manifests: ${manifests[*]:-none})"
    elif [[ ${#manifests[@]} -gt 0 ]]; then
        icd_note="standard folders: ${manifests[*]}"
    else
        icd_note="none found (no manifest in ${icd_dirs[*]}, no libGLX_nvidia.so.0): expect no adapter"
    fi
fi
loader_choice=${AUTOGRASP_KIT_LOADER:-auto}
system_loader=$(find_lib libvulkan.so.1 || true)
case "$loader_choice" in
    bundled) use_bundled=1 ;;
    system) use_bundled= ;;
    *) if [[ -n "$system_loader" ]]; then use_bundled=; else use_bundled=1; fi ;;
esac
if [[ -n "$use_bundled" ]]; then
    export LD_LIBRARY_PATH=$work/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
    loader_note="the kit's ($work/lib/libvulkan.so.1; system: ${system_loader:-none})"
else
    loader_note="the system's ($system_loader)"
fi

# ---------------------------------------------------------------- steps
failed_outputs=()
# step NAME LIMIT_S OUTFILE CMD...: run with a time limit, stdout to
# OUTFILE, stderr to OUTFILE.err (the same file for `-`).
step() {
    local name=$1 limit=$2 file=$3
    shift 3
    if [[ -n "${KIT_ONLY:-}" && " $KIT_ONLY " != *" $name "* ]]; then
        return 0
    fi
    limit=$(awk -v a="$limit" -v s="$scale" 'BEGIN { printf "%d", a * s }')
    log "step $name (limit ${limit}s): $*"
    local t0 rc
    t0=$(date +%s)
    if declare -F "$1" >/dev/null; then
        # a function of this script (its commands carry their own limits)
        "$@" >"$res/$file" 2>"$res/$file.err"
    else
        timeout --kill-after=5 "$limit" "$@" >"$res/$file" 2>"$res/$file.err"
    fi
    rc=$?
    local dt=$(($(date +%s) - t0))
    [[ $rc -eq 124 || $rc -eq 137 ]] && log "step $name ran past its ${limit}s limit"
    printf '%s\t%s\t%s\n' "$name" "$rc" "$dt" >>"$res/steps.tsv"
    [[ $rc -ne 0 ]] && failed_outputs+=("$name:$res/$file")
    log "step $name: exit $rc in ${dt}s"
}

env_report() {
    echo "kit: $kit ($(head -2 "$kit/MANIFEST" | tail -1))"
    echo "host: $(uname -srm); $(nproc) CPUs"
    echo "icd: $icd_note"
    echo "loader: $loader_note"
    echo "WGPU_BACKEND=$WGPU_BACKEND AUTOGRASP_ADAPTER=${AUTOGRASP_ADAPTER:-} AUTOGRASP_GPU_PLAN=${AUTOGRASP_GPU_PLAN:-} AUTOGRASP_FORCE_F32=${AUTOGRASP_FORCE_F32:-}"
    if command -v nvidia-smi >/dev/null 2>&1; then
        timeout 10 nvidia-smi --query-gpu=name,driver_version,clocks.max.sm,memory.total --format=csv
    else
        echo "nvidia-smi: not installed"
    fi
    if command -v vulkaninfo >/dev/null 2>&1; then
        timeout 10 vulkaninfo --summary 2>&1 | head -60
    else
        echo "vulkaninfo: not installed"
    fi
}

log "results in $res; binaries in $bin"
# The limits add up to 286 s (times KIT_TIME_SCALE). The quick steps that
# give figures come first, so that slow or stuck tests cannot cost them.
steps=${KIT_BENCH_STEPS:-100}
warmup=${KIT_BENCH_WARMUP:-3}
step env 10 env.txt env_report
step devices 15 devices.txt "$bin/autograsp" devices
step verify 20 verify.json "$bin/autograsp" verify --device gpu --json
step explain 8 explain.txt "$bin/autograsp" bench --device gpu --config paper --explain
step explain_h100 8 explain-h100.txt "$bin/autograsp" bench --device gpu --config paper --explain=h100
step bench 25 bench.json "$bin/autograsp" bench --device gpu --config paper --per-kernel --json \
    --steps "$steps" --warmup "$warmup"
step bench_portable 20 bench-portable.json env AUTOGRASP_GPU_PLAN=portable \
    "$bin/autograsp" bench --device gpu --config paper --per-kernel --json --steps "$steps" --warmup "$warmup"
# shellcheck disable=SC2086 # the filters are words
step gpu_ops 75 test-gpu-ops.txt "$bin/gpu_ops" --test-threads=1 ${KIT_GPU_OPS_TESTS:-}
# shellcheck disable=SC2086
step gpu_decoder 105 test-gpu-decoder.txt "$bin/gpu_decoder" --test-threads=1 ${KIT_GPU_DECODER_TESTS:-}

failed=$(awk -F'\t' 'NR > 1 && $2 != 0 { printf "%s(%s) ", $1, $2 }' "$res/steps.tsv")
if [[ -n "$failed" ]]; then
    log "done in $(($(date +%s) - started)) s; failed: $failed(see $res/steps.tsv and the .err files)"
    # What each failed step last wrote, so that a log that is all one has
    # (CI's) says why.
    for entry in "${failed_outputs[@]}"; do
        name=${entry%%:*}
        file=${entry#*:}
        for f in "$file" "$file.err"; do
            [[ -s "$f" ]] || continue
            echo "--- step $name: the last lines of $f" >&2
            tail -n 15 "$f" >&2
        done
    done
    exit 1
fi
log "done in $(($(date +%s) - started)) s; every step exited 0; results in $res"
