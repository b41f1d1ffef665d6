#!/usr/bin/env bash
# Population training on a CUDA GPU, in one command of about 8 minutes: the CUDA tests (a single run and a
# population give the CPU's first updates and resume there), then seeds x agent steps/s of Hopper-P
# populations of 5, 20 and 50 seeds (learning steps on the GPU, environments on the CPU cores), and
# the 5 seeds one after another on the same machine for the ratio. Needs a CUDA build of torch and
# the project's other dependencies. Writes JSON lines and logs to $OUT (default gpu-population/).
#
#   OUT=gpu-population bash benchmarks/gpu_population.sh
set -euo pipefail
OUT=${OUT:-gpu-population}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name())" \
  | tee "$OUT/device.txt"
nproc | tee -a "$OUT/device.txt"
python -m pytest -q -p no:cacheprovider tests -k cuda 2>&1 | tee "$OUT/cuda-tests.txt"
python benchmarks/population.py --task Hopper-P --seeds 5 --seconds 20 --device cuda --json | tee "$OUT/population.jsonl"
for n in 20 50; do
  python benchmarks/population.py --task Hopper-P --seeds $n --seconds 20 --device cuda --no-single --json \
    | tee -a "$OUT/population.jsonl"
done
