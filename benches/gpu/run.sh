#!/usr/bin/env bash
# The GPU check of issue 27, one prepared script for a machine with a GPU, in about ten minutes:
# builds the bake-only binary with the GPU path (unless MESH2NERF_BIN names one), then
# benches/gpu/gpu_bench.py: the GPU's hits against the CPU's on the same rays and bakes, and
# rays/s of the GPU against the CPU and native Embree (where libembree3 is installed).
#   benches/gpu/run.sh [--quick]      # results in $OUT (the device machine's) or target/bench/gpu
# Needs a Vulkan driver for the GPU (NVIDIA's ships one) and python3; no network where
# MESH2NERF_BIN is given or the crates are vendored. Training on the GPU is not implemented yet.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${OUT:-target/bench/gpu}
mkdir -p "$out"
bin=${MESH2NERF_BIN:-}
if [ -z "$bin" ]; then
  # Without burn and object storage: the bake and the ray caster only, which is what is timed.
  cargo build --release --locked --no-default-features --features gpu --target-dir target/gpu-bench
  bin=target/gpu-bench/release/mesh2nerf
fi
{ nvidia-smi || true; } | head -15
python3 benches/gpu/gpu_bench.py --bin "$bin" --out "$out" "$@" | tee "$out/gpu.md"
