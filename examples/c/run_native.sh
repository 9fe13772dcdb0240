#!/usr/bin/env bash
# Builds srcloc's C ABI and runs examples/c/localize_images.c on real query images, built
# against the static library, the shared one, and with AddressSanitizer + UBSan
# (common.sh): `run_native.sh EXPORT_DIR QUERY_DIR NAME...` (what tests/test_native.py
# prepares from the SUN3D sample in a separate Python process; this one runs no Python).
# ONNX Runtime is loaded from ORT_DYLIB_PATH (the onnxruntime wheel's libonnxruntime.so).
# Works from any directory.
set -euo pipefail
export_dir="$(realpath "$1")" query_dir="$(realpath "$2")"
shift 2
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

cargo build --release -q -p srcloc_capi --lib
build_and_run examples/c/localize_images.c "$export_dir" "$query_dir" "$@"
