#!/usr/bin/env bash
# Builds srcloc's C ABI, writes a synthetic RANSAC problem with its ground truth, and runs
# examples/c/localize.c on it built against the static library, the shared one, and with
# AddressSanitizer + UBSan (common.sh). Works from any directory.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

cargo build --release -q -p srcloc_capi --lib --example write_problem
"$lib_dir/examples/write_problem" "$work/problem.bin"
build_and_run examples/c/localize.c "$work/problem.bin"
