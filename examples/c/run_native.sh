#!/usr/bin/env bash
# Builds srcloc's C ABI and compiles examples/c/localize_images.c against the static and
# the shared library, then once more with AddressSanitizer (leak check included) and UBSan,
# and runs each on real query images: `run_native.sh EXPORT_DIR QUERY_DIR NAME...` (what
# tests/test_native.py prepares from the SUN3D sample in a separate Python process; this
# one runs no Python). ONNX Runtime is loaded from ORT_DYLIB_PATH (the onnxruntime wheel's
# libonnxruntime.so). Works from any directory and honours CARGO_TARGET_DIR.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
export_dir="$1" query_dir="$2"
shift 2
cd "$root"
target_dir="$(cargo metadata --format-version 1 --no-deps |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
lib_dir="$target_dir/release"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

cargo build --release -q -p srcloc_capi --lib

cc="${CC:-cc}"
cflags=(-std=c99 -O2 -g -Wall -Wextra -Werror -I crates/srcloc_capi/include)
libs=(-lgcc_s -lutil -lrt -lpthread -lm -ldl)
"$cc" "${cflags[@]}" examples/c/localize_images.c "$lib_dir/libsrcloc_capi.a" "${libs[@]}" \
    -o "$work/localize_static"
"$cc" "${cflags[@]}" examples/c/localize_images.c -L "$lib_dir" -lsrcloc_capi -lm \
    -Wl,-rpath,"$lib_dir" -o "$work/localize_shared"
"$cc" "${cflags[@]}" -O1 -fsanitize=address,undefined -fno-omit-frame-pointer \
    -fno-sanitize-recover=all examples/c/localize_images.c "$lib_dir/libsrcloc_capi.a" \
    "${libs[@]}" -o "$work/localize_asan"

echo "== static library"
"$work/localize_static" "$export_dir" "$query_dir" "$@"
echo "== shared library"
"$work/localize_shared" "$export_dir" "$query_dir" "$@"
echo "== static library, AddressSanitizer + LeakSanitizer + UBSan"
ASAN_OPTIONS=detect_leaks=1:exitcode=1 "$work/localize_asan" "$export_dir" "$query_dir" "$@"
