#!/usr/bin/env bash
# Build libautograsp and install it into PREFIX like a C library:
#
#   PREFIX/include/autograsp.h
#   PREFIX/lib/libautograsp.a
#   PREFIX/lib/libautograsp.so.VERSION      soname libautograsp.so.0
#   PREFIX/lib/libautograsp.so.0 -> libautograsp.so.VERSION
#   PREFIX/lib/libautograsp.so   -> libautograsp.so.0
#   PREFIX/lib/pkgconfig/autograsp.pc         shared: -lautograsp; Libs.private:
#                                             the system libraries libautograsp.a needs
#   PREFIX/lib/pkgconfig/autograsp-static.pc  static: libautograsp.a and those libraries
#
# Usage: engine/capi/install.sh [--debug] [--no-gpu] [--target TRIPLE] PREFIX
#   --debug          the dev profile (default: --release)
#   --no-gpu         without the `gpu` feature: no GPU stack linked
#                    (AG_DEVICE_GPU is then AG_ERR_DEVICE)
#   --target TRIPLE  cross-build, e.g. aarch64-unknown-linux-gnu (set
#                    CARGO_TARGET_<TRIPLE>_LINKER, e.g. aarch64-linux-gnu-gcc)
# CARGO_TARGET_DIR is honoured. Then:
#   export PKG_CONFIG_PATH=PREFIX/lib/pkgconfig
#   cc host.c $(pkg-config --cflags --libs autograsp)          # shared
#   cc host.c $(pkg-config --cflags --libs autograsp-static)   # static
set -euo pipefail

usage() {
    sed -n 's/^# \{0,1\}//; 2,/^set -euo/p' "$0" | sed '$d'
}

profile=release
features=()
target=
prefix=
while [ $# -gt 0 ]; do
    case "$1" in
    --debug) profile=debug ;;
    --no-gpu) features=(--no-default-features) ;;
    --target)
        [ $# -ge 2 ] || { echo "install.sh: --target needs a triple" >&2; exit 2; }
        target=$2
        shift
        ;;
    --target=*) target=${1#--target=} ;;
    -h | --help) usage; exit 0 ;;
    -*) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *)
        [ -z "$prefix" ] || { echo "install.sh: one PREFIX only (got $prefix and $1)" >&2; exit 2; }
        prefix=$1
        ;;
    esac
    shift
done
[ -n "$prefix" ] || { echo "install.sh: PREFIX is missing (see --help)" >&2; exit 2; }

here=$(cd "$(dirname "$0")" && pwd)
manifest=$here/Cargo.toml
version=$(sed -n 's/^version = "\([0-9][0-9.]*\)"$/\1/p' "$manifest" | head -n 1)
soname_major=$(sed -n 's/^const SONAME_MAJOR: u32 = \([0-9][0-9]*\);$/\1/p' "$here/build.rs")
[ -n "$version" ] && [ -n "$soname_major" ] ||
    { echo "install.sh: cannot read the version ($manifest) or the soname (build.rs)" >&2; exit 1; }

target_dir=$(cargo metadata --format-version 1 --no-deps --manifest-path "$manifest" |
    sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
[ -n "$target_dir" ] || { echo "install.sh: cargo metadata gave no target directory" >&2; exit 1; }
out=$target_dir/${target:+$target/}$profile

# One build of both libraries; rustc prints the system libraries the
# static library needs (cargo replays the note when the build is fresh).
args=(rustc --manifest-path "$manifest" --lib --crate-type staticlib,cdylib "${features[@]}")
[ "$profile" = release ] && args+=(--release)
[ -n "$target" ] && args+=(--target "$target")
log=$(mktemp)
trap 'rm -f "$log"' EXIT
status=0
cargo "${args[@]}" -- --print native-static-libs 2>"$log" || status=$?
grep -v 'native-static-libs' "$log" >&2 || true
[ "$status" -eq 0 ] || exit "$status"
native=$(sed -n 's/.*note: native-static-libs: //p' "$log" | tail -n 1)
[ -n "$native" ] || { echo "install.sh: rustc did not print the native static libraries" >&2; exit 1; }

for f in libautograsp.a libautograsp.so; do
    [ -f "$out/$f" ] || { echo "install.sh: the build left no $out/$f" >&2; exit 1; }
done

mkdir -p "$prefix/include" "$prefix/lib/pkgconfig"
prefix=$(cd "$prefix" && pwd)
# Each destination is removed first: nothing is written through a link
# left there.
put() { # MODE SOURCE DEST
    rm -f "$3"
    install -m "$1" "$2" "$3"
}
put 644 "$here/autograsp.h" "$prefix/include/autograsp.h"
put 644 "$out/libautograsp.a" "$prefix/lib/libautograsp.a"
put 755 "$out/libautograsp.so" "$prefix/lib/libautograsp.so.$version"
rm -f "$prefix/lib/libautograsp.so.$soname_major" "$prefix/lib/libautograsp.so"
ln -s "libautograsp.so.$version" "$prefix/lib/libautograsp.so.$soname_major"
ln -s "libautograsp.so.$soname_major" "$prefix/lib/libautograsp.so"

pc_head="prefix=$prefix
exec_prefix=\${prefix}
libdir=\${exec_prefix}/lib
includedir=\${prefix}/include
"
rm -f "$prefix/lib/pkgconfig/autograsp.pc" "$prefix/lib/pkgconfig/autograsp-static.pc"
cat >"$prefix/lib/pkgconfig/autograsp.pc" <<EOF
${pc_head}
Name: autograsp
Description: C ABI of autograsp, the policy engine of a prosthetic hand (shared library)
Version: $version
Cflags: -I\${includedir}
Libs: -L\${libdir} -lautograsp
Libs.private: $native
EOF
cat >"$prefix/lib/pkgconfig/autograsp-static.pc" <<EOF
${pc_head}
Name: autograsp-static
Description: C ABI of autograsp, the policy engine of a prosthetic hand (libautograsp.a)
Version: $version
Cflags: -I\${includedir}
Libs: \${libdir}/libautograsp.a $native
EOF
echo "installed autograsp $version (${target:-$(uname -m)}, $profile${features:+, no GPU}) into $prefix"
