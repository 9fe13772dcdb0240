#!/usr/bin/env bash
# Builds srcloc's C ABI, writes a synthetic RANSAC problem with its ground truth, compiles
# examples/c/localize.c with the system C compiler against the static library (and once
# against the shared one), runs both, then once more built with AddressSanitizer (leak
# check included) and UBSan. Not valgrind: 3.19 (Debian 12) stops with SIGILL on the AVX2
# sampling path of ransac_core (a reg-reg `vmovq`, VEX 0F D6, that it does not decode).
# Works from any directory and honours CARGO_TARGET_DIR (the Makefile moves it).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
target_dir="$(cargo metadata --format-version 1 --no-deps |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
lib_dir="$target_dir/release"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

cargo build --release -q -p srcloc_capi --lib --example write_problem
"$lib_dir/examples/write_problem" "$work/problem.bin"

cc="${CC:-cc}"
cflags=(-std=c99 -O2 -g -Wall -Wextra -Werror -I crates/srcloc_capi/include)
# The static library needs the system libraries Rust's std uses (rustc
# --print native-static-libs lists them for this platform).
"$cc" "${cflags[@]}" examples/c/localize.c "$lib_dir/libsrcloc_capi.a" \
    -lgcc_s -lutil -lrt -lpthread -lm -ldl -o "$work/localize_static"
"$cc" "${cflags[@]}" examples/c/localize.c -L "$lib_dir" -lsrcloc_capi -lm \
    -Wl,-rpath,"$lib_dir" -o "$work/localize_shared"

echo "== static library"
"$work/localize_static" "$work/problem.bin"
echo "== shared library"
"$work/localize_shared" "$work/problem.bin"
echo "== static library, AddressSanitizer + LeakSanitizer + UBSan"
# A missing srcloc_*_free or a read past a buffer fails here (the Rust side allocates
# through the same malloc, so LeakSanitizer sees its handles too).
"$cc" "${cflags[@]}" -O1 -fsanitize=address,undefined -fno-omit-frame-pointer \
    -fno-sanitize-recover=all examples/c/localize.c "$lib_dir/libsrcloc_capi.a" \
    -lgcc_s -lutil -lrt -lpthread -lm -ldl -o "$work/localize_asan"
ASAN_OPTIONS=detect_leaks=1:exitcode=1 "$work/localize_asan" "$work/problem.bin"
