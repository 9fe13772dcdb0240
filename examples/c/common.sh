# Sourced by run.sh and run_native.sh: the C ABI built once, and `build_and_run PROGRAM.c
# ARG...`, which compiles PROGRAM against the static library, the shared one, and the static
# one with AddressSanitizer (leak check included) and UBSan, and runs each with ARG....
# Not valgrind: 3.19 (Debian 12) stops with SIGILL on the AVX2 sampling path of ransac_core
# (a reg-reg `vmovq`, VEX 0F D6, that it does not decode). Honours CARGO_TARGET_DIR (the
# Makefile moves it) and CC.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
target_dir="$(cargo metadata --format-version 1 --no-deps |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
lib_dir="$target_dir/release"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

cc="${CC:-cc}"
cflags=(-std=c99 -O2 -g -Wall -Wextra -Werror -I crates/srcloc_capi/include)
# The static library needs the system libraries Rust's std uses (rustc
# --print native-static-libs lists them for this platform).
libs=(-lgcc_s -lutil -lrt -lpthread -lm -ldl)

build_and_run() {
    local program="$1"
    shift
    "$cc" "${cflags[@]}" "$program" "$lib_dir/libsrcloc_capi.a" "${libs[@]}" \
        -o "$work/static"
    "$cc" "${cflags[@]}" "$program" -L "$lib_dir" -lsrcloc_capi -lm \
        -Wl,-rpath,"$lib_dir" -o "$work/shared"
    # A missing srcloc_*_free or a read past a buffer fails here (the Rust side allocates
    # through the same malloc, so LeakSanitizer sees its handles too).
    "$cc" "${cflags[@]}" -O1 -fsanitize=address,undefined -fno-omit-frame-pointer \
        -fno-sanitize-recover=all "$program" "$lib_dir/libsrcloc_capi.a" "${libs[@]}" \
        -o "$work/asan"
    echo "== static library"
    "$work/static" "$@"
    echo "== shared library"
    "$work/shared" "$@"
    echo "== static library, AddressSanitizer + LeakSanitizer + UBSan"
    ASAN_OPTIONS=detect_leaks=1:exitcode=1 "$work/asan" "$@"
}
