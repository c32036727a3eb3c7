#!/usr/bin/env bash
# benches/gpu-kit.sh OUT: build, on this machine, a self-contained folder
# (at most 60 MiB) that tests and benchmarks the GPU path on a bare x86-64
# Linux machine with a GPU driver and nothing else: no Rust toolchain, no
# network, no ../shared, perhaps no Vulkan loader (issue 24).
#
#   benches/gpu-kit.sh /tmp/kit          # release build (the default)
#   KIT_PROFILE=dev benches/gpu-kit.sh /tmp/kit   # CI: reuse the debug build
#   ... carry /tmp/kit to the GPU machine ...
#   /tmp/kit/run.sh                      # results in /tmp/kit/results/
#   OUT=/somewhere /tmp/kit/run.sh       # results in /somewhere/
#
# The folder holds:
#   run.sh           the device script (see kit-run.sh beside this file);
#   payload.tar.gz   stripped binaries (bin/autograsp and the GPU test
#                    binaries bin/gpu_ops, bin/gpu_decoder), the fixtures
#                    those tests need (fixtures/tiny, fixtures/paper256) and
#                    a Vulkan loader (lib/libvulkan.so.1, used only where
#                    the system has none); gzip, since the fixtures' F16
#                    weights barely compress and gzip is on every system;
#   MANIFEST         what went in: commit, profile, sizes, sha256 sums.
#
# Environment:
#   KIT_PROFILE         cargo profile (default release; `dev` reuses the
#                       debug build of `cargo test`, for CI: the kit is then
#                       larger than 60 MiB, and the size check is skipped)
#   KIT_CARGO_SELECT    which packages cargo builds the tests of (default
#                       `--test gpu_ops --test gpu_decoder`; CI passes
#                       `--workspace` so that the test step's build, with
#                       the workspace's feature set, is reused as it is)
#   AUTOGRASP_FIXTURES  where the fixtures are (default ../shared/fixtures)
#   KIT_VULKAN_LOADER   the libvulkan.so.1 to carry (default: this
#                       machine's, from ldconfig)
set -uo pipefail

die() {
    echo "gpu-kit: $*" >&2
    exit 2
}

[[ $# -eq 1 && -n "$1" ]] || die "usage: benches/gpu-kit.sh OUT (a new or empty folder)"
out=$1
cd "$(dirname "${BASH_SOURCE[0]}")/.." || die "no repository root"
root=$(pwd)
profile=${KIT_PROFILE:-release}
fixtures=${AUTOGRASP_FIXTURES:-$root/../shared/fixtures}
limit=$((60 * 1024 * 1024))

if [[ -e "$out" ]]; then
    [[ -d "$out" && ! -L "$out" ]] || die "$out exists and is not a folder"
    [[ -z "$(ls -A "$out")" ]] || die "$out is not empty (the kit is only written into a new or empty folder)"
fi
for f in tiny/case.safetensors tiny/checkpoint.safetensors paper256/case.safetensors paper256/checkpoint.safetensors; do
    [[ -f "$fixtures/$f" ]] || die "missing fixture $fixtures/$f (set AUTOGRASP_FIXTURES)"
done
command -v cargo >/dev/null || die "cargo is needed to build the kit (not to run it)"
command -v python3 >/dev/null || die "python3 is needed to read cargo's JSON messages"

loader=${KIT_VULKAN_LOADER:-}
if [[ -z "$loader" ]]; then
    loader=$(ldconfig -p 2>/dev/null | awk '/libvulkan\.so\.1 .*x86-64/ { print $NF; exit }')
fi
[[ -n "$loader" && -f "$loader" ]] || die "no libvulkan.so.1 to carry (install libvulkan1 or set KIT_VULKAN_LOADER)"

stage=$(mktemp -d) || die "mktemp failed"
trap 'rm -rf "$stage"' EXIT
mkdir -p "$stage/bin" "$stage/lib" "$stage/fixtures" || die "cannot write $stage"

select=${KIT_CARGO_SELECT:---test gpu_ops --test gpu_decoder}
echo "gpu-kit: building (profile $profile, cargo test $select)" >&2
# The GPU test binaries and the CLI they run (built for them: the
# integration tests need it), found from cargo's own record of what it
# built.
# shellcheck disable=SC2086 # $select is words
cargo test --profile "$profile" --no-run --message-format=json $select \
    >"$stage/cargo.json" || die "building the GPU tests failed"
python3 - "$stage/cargo.json" >"$stage/tests.txt" <<'EOF' || die "binaries missing from cargo's messages"
import json, sys
# (kind, name) -> whether the artifact is a libtest harness. `cargo test`
# also builds src/main.rs as a unit-test harness, a second executable of
# kind "bin" named autograsp (profile.test true): that one is not the CLI.
want = {("bin", "autograsp"): False, ("test", "gpu_ops"): True, ("test", "gpu_decoder"): True}
found = {}
for line in open(sys.argv[1]):
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") != "compiler-artifact" or not m.get("executable"):
        continue
    t = m.get("target", {})
    harness = bool(m.get("profile", {}).get("test"))
    for kind in t.get("kind", []):
        key = (kind, t.get("name"))
        if want.get(key) is harness:
            if found.get(t["name"], m["executable"]) != m["executable"]:
                sys.exit("two executables for %s %s: %s and %s" % (kind, t["name"], found[t["name"]], m["executable"]))
            found[t["name"]] = m["executable"]
if len(found) != len(want):
    sys.exit("found only %s" % sorted(found))
for name, exe in sorted(found.items()):
    print(name, exe)
EOF

strip_to() {
    # strip a copy; the build's own binary is left as it is
    cp "$1" "$2" && strip --strip-all "$2" && chmod 755 "$2"
}
while read -r name exe; do
    strip_to "$exe" "$stage/bin/$name" || die "cannot strip $exe"
done <"$stage/tests.txt"
# The packed CLI must be the CLI (`autograsp X.Y.Z`), not a test harness.
cli_version=$("$stage/bin/autograsp" --version 2>&1 </dev/null) || true
[[ "$cli_version" == "autograsp "[0-9]* ]] ||
    die "$(sed -n 's/^autograsp //p' "$stage/tests.txt") is not the autograsp CLI: --version printed '${cli_version:0:200}'"
cp -L "$loader" "$stage/lib/libvulkan.so.1" || die "cannot copy $loader"
for fx in tiny paper256; do
    mkdir -p "$stage/fixtures/$fx"
    cp "$fixtures/$fx"/*.safetensors "$fixtures/$fx"/frame.png "$stage/fixtures/$fx/" ||
        die "cannot copy fixture $fx"
done

mkdir -p "$out" || die "cannot create $out"
tar -C "$stage" -cf - bin lib fixtures | gzip -9 >"$out/payload.tar.gz" || die "packing failed"
cp benches/kit-run.sh "$out/run.sh" && chmod 755 "$out/run.sh" || die "cannot write $out/run.sh"

{
    echo "autograsp GPU device kit"
    echo "commit: $(git rev-parse HEAD 2>/dev/null || echo unknown)$(git diff --quiet HEAD 2>/dev/null || echo ' (with uncommitted changes)')"
    echo "built: $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(uname -srm), profile $profile"
    echo "rustc: $(rustc --version 2>/dev/null || echo unknown)"
    echo "vulkan loader: $loader"
    echo "files (unpacked bytes, sha256):"
    (cd "$stage" && find bin lib fixtures -type f | sort | while read -r f; do
        printf '  %-40s %10d %s\n' "$f" "$(stat -c %s "$f")" "$(sha256sum "$f" | cut -d' ' -f1)"
    done)
} >"$out/MANIFEST"

size=$(du -sb "$out" | cut -f1)
echo "gpu-kit: $out is $size bytes ($((size / 1024 / 1024)) MiB; limit $((limit / 1024 / 1024)) MiB)" >&2
if [[ "$profile" == release && "$size" -gt "$limit" ]]; then
    die "the kit is over 60 MiB"
fi
echo "gpu-kit: done; carry $out and run $out/run.sh there" >&2
