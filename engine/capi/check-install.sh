#!/usr/bin/env bash
# Check engine/capi/install.sh as a C host would use it (CI runs this):
# install into a fresh prefix (this script's options go to install.sh),
# check the layout and the soname, then build the examples with nothing
# but pkg-config against that prefix and run them on the tiny fixture:
#   - host.c against the shared library (autograsp.pc), and under valgrind
#     too where it is installed (AUTOGRASP_REQUIRE_VALGRIND=1 requires it);
#   - host.cpp, the RAII wrapper, against the shared library;
#   - host.c against the static library (autograsp-static.pc), which must
#     not need libautograsp.so.
# With --target aarch64-unknown-linux-gnu it cross-links host.c statically
# with aarch64-linux-gnu-gcc and runs it under qemu-aarch64 where that is
# installed.
#
# Usage: engine/capi/check-install.sh [install.sh options but PREFIX]
# The fixtures folder is ../shared/fixtures beside the repository, or
# AUTOGRASP_FIXTURES.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
fixtures=${AUTOGRASP_FIXTURES:-$repo/../shared/fixtures}
checkpoint=$fixtures/tiny/checkpoint.safetensors
[ -f "$checkpoint" ] || { echo "check-install.sh: no $checkpoint" >&2; exit 1; }

target=
for ((i = 1; i <= $#; i++)); do
    case "${!i}" in
    --target) j=$((i + 1)); target=${!j} ;;
    --target=*) target=${!i#--target=} ;;
    esac
done

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
prefix=$work/prefix
"$here/install.sh" "$@" "$prefix"

fail() { echo "check-install.sh: $*" >&2; exit 1; }
lib=$prefix/lib
for f in include/autograsp.h lib/libautograsp.a lib/pkgconfig/autograsp.pc \
    lib/pkgconfig/autograsp-static.pc; do
    [ -f "$prefix/$f" ] || fail "$f is not installed"
done
[ "$(readlink "$lib/libautograsp.so")" = libautograsp.so.0 ] || fail "libautograsp.so -> $(readlink "$lib/libautograsp.so")"
real=$(readlink "$lib/libautograsp.so.0")
[ -f "$lib/$real" ] && [ ! -L "$lib/$real" ] || fail "libautograsp.so.0 -> $real is not the library"
soname=$(readelf -d "$lib/$real" | sed -n 's/.*(SONAME).*\[\(.*\)\]/\1/p')
[ "$soname" = libautograsp.so.0 ] || fail "the soname is '$soname', expected libautograsp.so.0"
echo "layout: include/autograsp.h, lib/libautograsp.a, lib/$real (soname $soname) and its links, two .pc files"

export PKG_CONFIG_PATH=$lib/pkgconfig
export PKG_CONFIG_LIBDIR=$lib/pkgconfig
grep -q '^Libs.private: -l' "$lib/pkgconfig/autograsp.pc" || fail "autograsp.pc has no Libs.private"
read -r -a shared_flags <<<"$(pkg-config --cflags --libs autograsp)"
read -r -a static_flags <<<"$(pkg-config --cflags --libs autograsp-static)"
echo "pkg-config --cflags --libs autograsp:        ${shared_flags[*]}"
echo "pkg-config --cflags --libs autograsp-static: ${static_flags[*]}"
cflags=(-std=c11 -Wall -Wextra -Werror -O1)

if [ -n "$target" ] && [ "$target" != "$(rustc -vV | sed -n 's/^host: //p')" ]; then
    [ "$target" = aarch64-unknown-linux-gnu ] || fail "no cross check for $target"
    aarch64-linux-gnu-gcc "${cflags[@]}" "$here/examples/host.c" "${static_flags[@]}" -o "$work/host-arm"
    file_kind=$(readelf -h "$work/host-arm" | sed -n 's/ *Machine: *//p')
    echo "cross-linked host.c against the aarch64 libautograsp.a: $file_kind"
    case "$file_kind" in *AArch64*) ;; *) fail "host-arm is $file_kind" ;; esac
    if command -v qemu-aarch64 >/dev/null; then
        qemu-aarch64 -L /usr/aarch64-linux-gnu "$work/host-arm" "$checkpoint" 2
    else
        echo "not run: qemu-aarch64 is not installed"
    fi
    echo "check-install.sh: the aarch64 static library links and runs"
    exit 0
fi

# Shared: the run path is the prefix's lib folder, as for any library
# installed outside the loader's default paths.
cc "${cflags[@]}" "$here/examples/host.c" "${shared_flags[@]}" -o "$work/host"
c++ -std=c++17 -Wall -Wextra -Werror -O1 "$here/examples/host.cpp" "${shared_flags[@]}" -o "$work/host-cpp"
cc "${cflags[@]}" "$here/examples/host.c" "${static_flags[@]}" -o "$work/host-static"
if readelf -d "$work/host-static" | grep -q 'libautograsp'; then
    fail "the static build still needs libautograsp.so"
fi
readelf -d "$work/host" | grep -q '\[libautograsp.so.0\]' || fail "host does not name libautograsp.so.0"

LD_LIBRARY_PATH=$lib "$work/host" "$checkpoint" 3
LD_LIBRARY_PATH=$lib "$work/host-cpp" "$checkpoint" 3
"$work/host-static" "$checkpoint" 3
if command -v valgrind >/dev/null; then
    LD_LIBRARY_PATH=$lib valgrind -q --leak-check=full --show-leak-kinds=definite \
        --errors-for-leak-kinds=definite --error-exitcode=97 "$work/host" "$checkpoint" 1
    echo "host.c under valgrind: no error, no definite leak"
elif [ "${AUTOGRASP_REQUIRE_VALGRIND:-}" = 1 ]; then
    fail "AUTOGRASP_REQUIRE_VALGRIND=1 but valgrind is not on PATH"
else
    echo "SKIPPED the valgrind run: valgrind is not on PATH"
fi
echo "check-install.sh: the C and C++ hosts build with pkg-config and run"
