#!/usr/bin/env bash
# The GPU check of the solver issue, in one run on a GPU machine (after benchmarks/gpu_prepare.sh here):
#   device run, carry [".whl", ".gl"], command: bash benchmarks/gpu_check.sh
# It installs the carried wheels and GL loaders, runs the GPU-side tests (the reduction, the LM loop and the
# high-pass against numpy), then bench_solver.py on the gpu and cpu paths at 12 and 50 controls, with the
# host's own work split out. Logs and JSON go to $OUT (or out/ when OUT is unset).
#
# `--here` rehearses it on the development machine: no system packages unpacked, no nvidia-smi, python3 being
# a Python 3.12 with numpy, scipy and pytest as on the GPU machine; GPU_CHECK_BENCH replaces the benchmark's
# arguments (a short run on llvmpipe).
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-out}
site=${GPU_CHECK_SITE:-/tmp/site}
mkdir -p "$out"
if [ "${1:-}" != "--here" ]; then
  for f in .gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
  vendor=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  [ -f "$vendor" ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$vendor
  nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,clocks.max.mem --format=csv | tee "$out/gpu.txt"
  export PRIMITEX_EGL_DEVICE=${PRIMITEX_EGL_DEVICE:-0}
fi
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" .whl/*.whl \
  || exit 1
export PYTHONPATH=$site PYTHONUNBUFFERED=1
python3 -c "from primitex.gl.context import renderer_name; print('GL renderer:', renderer_name())" | tee -a "$out/gpu.txt"
python3 -m pytest -q -p no:cacheprovider tests/test_gram.py tests/test_highpass.py tests/test_projector.py \
  2>&1 | tee "$out/tests_gpu.log" | tail -5
bench=${GPU_CHECK_BENCH:---controls 12 50 --paths gpu cpu --track-paths gpu gpu-host cpu --frames 12 --steps 5 --host-split}
# shellcheck disable=SC2086
python3 benchmarks/bench_solver.py $bench --json "$out/bench_solver_gpu.json" 2>&1 | tee "$out/bench_solver_gpu.log"
