#!/usr/bin/env bash
# The feeder-scaling benchmark and the environments' throughput on a GPU machine (the device tool), in one run:
#   bash benchmarks/device_scaling.sh [OUT]     (writes OUT/feeder_scaling.txt, OUT/feeder_scaling.png)
# It installs the package with JAX's CUDA wheels, then times every IEEE feeder (13 to 8,500 nodes) at batch
# 1 and 64 against OpenDSS on the same machine's CPU, and the environments of ieee123_3mg and ieee8500_4mg at
# 256 to 16,384 envs. On a CPU machine it runs the same at small sizes (DEVICE_SMALL=1: 13-node feeder, 16
# envs), which is how it is tested.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-device_out}}"
mkdir -p "$out"
if [ -z "${DEVICE_SMALL:-}" ]; then
    python3 -m venv .venv-device && . .venv-device/bin/activate
    pip install -q -e . "jax[cuda12]"
    feeders=13,34,37,123,8500 cases=ieee123_3mg,ieee8500_4mg n_envs=256,1024,4096,16384 seconds=2
else
    feeders=13 cases=ieee13_2mg n_envs=16 seconds=0.05
fi
python -m benchmarks.feeder_scaling --feeders "$feeders" --seconds "$seconds" --no-dense \
    --figure "$out/feeder_scaling.png" --cases "$cases" --n-envs "$n_envs" | tee "$out/feeder_scaling.txt"
