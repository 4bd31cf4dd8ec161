#!/usr/bin/env bash
# The GPU check, prepared to run once on a lent CUDA machine (device tool), well inside 10 minutes:
#   bash benchmarks/gpu.sh            # writes $OUT/RESULTS.md (or benchmarks/RESULTS.md without $OUT)
# It installs nothing beyond the package itself (the machine has torch with CUDA), runs the gpu-marked
# tests, then the throughput grid on cuda for n = 20 and 40 and B up to 65536.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps -e . || true
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))"
python3 -m pytest -q -m gpu tests/test_gpu.py -p no:doctest
python3 benchmarks/solve_throughput.py --device cuda --sizes 1,1024,8192,65536 --elements 20,40 --no-scipy \
  --section solve_throughput_gpu --json "${OUT:-benchmarks}/solve_throughput_gpu.json"
if [ -n "${OUT:-}" ]; then cp benchmarks/RESULTS.md "$OUT/RESULTS.md"; fi
