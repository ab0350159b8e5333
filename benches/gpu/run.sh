#!/usr/bin/env bash
# The GPU check of issue 27, one prepared script for a machine with a GPU, in about ten minutes:
# builds the bake-only binary with the GPU path (unless MESH2NERF_BIN names one), then
# benches/gpu/gpu_bench.py: the GPU's hits against the CPU's on the same rays and bakes, and
# rays/s of the GPU against the CPU and native Embree (where libembree3 is installed).
# With --train, also benches/gpu/train_bench.py: the NGP step and the generator's iteration
# (the paper's shapes on the GPU) on each device, with a full build (MESH2NERF_TRAIN_BIN, or
# built here: burn's wgpu backend makes that build long, so bring one where time is short), and
# benches/gpu_kernels.rs: the fused kernels against their plain twins (built here unless
# MESH2NERF_KERNELS_BIN names that bench's binary).
#   benches/gpu/run.sh [--quick] [--train]   # results in $OUT (the device machine's) or target/bench/gpu
# Needs a Vulkan driver for the GPU (NVIDIA's ships one) and python3; no network where the
# binaries are given or the crates are vendored.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${OUT:-target/bench/gpu}
mkdir -p "$out"
train=0
quick=()
for a in "$@"; do
  case $a in
    --train) train=1 ;;
    --quick) quick=(--quick) ;;
    *) echo "unknown option $a" >&2; exit 2 ;;
  esac
done
bin=${MESH2NERF_BIN:-}
if [ -z "$bin" ]; then
  # Without burn and object storage: the bake and the ray caster only, which is what is timed.
  cargo build --release --locked --no-default-features --features gpu --target-dir target/gpu-bench
  bin=target/gpu-bench/release/mesh2nerf
fi
{ nvidia-smi || true; } | head -15
python3 benches/gpu/gpu_bench.py --bin "$bin" --out "$out" "${quick[@]}" | tee "$out/gpu.md"
if [ "$train" = 1 ]; then
  tbin=${MESH2NERF_TRAIN_BIN:-}
  if [ -z "$tbin" ]; then
    cargo build --release --locked --target-dir target/gpu-bench-train
    tbin=target/gpu-bench-train/release/mesh2nerf
  fi
  devices=cpu,wgpu
  if "$tbin" train-scene --help | grep -q "cuda"; then devices=cpu,wgpu,cuda; fi
  kbin=${MESH2NERF_KERNELS_BIN:-}
  if [ -z "$kbin" ]; then
    cargo bench --locked --bench gpu_kernels --target-dir target/gpu-bench-train -- --json "$out/gpu_kernels.json" \
      | tee -a "$out/gpu.md"
  else
    "$kbin" --json "$out/gpu_kernels.json" | tee -a "$out/gpu.md"
  fi
  python3 benches/gpu/train_bench.py --bin "$tbin" --out "$out" --devices "$devices" "${quick[@]}" \
    | tee -a "$out/gpu.md"
fi
