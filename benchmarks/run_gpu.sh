#!/usr/bin/env bash
# The GPU checks and benchmarks of one device session, run from the repository root of a GPU machine.
#   bash benchmarks/run_gpu.sh tests    GPU tests: kernels, cache (sync-free, CUDA graph), StreamVGGT full size
#   bash benchmarks/run_gpu.sh kernels  kernel microbenchmarks (benchmarks/bench_kernels.py)
#   bash benchmarks/run_gpu.sh stream   end-to-end benchmark (benchmarks/bench_stream.py) and the peers' baseline
# Needs StreamVGGT's public src/ at .third_party/src (STREAMVGGT_SRC) for the model parts, optionally
# InfiniteVGGT's at .third_party/infinite/src, and pytest (wheels in .whl/ are installed when present).
# Logs and results go to ${OUT:-benchmarks/results}.
set -uo pipefail
out="${OUT:-benchmarks/results}"
mkdir -p "$out"
if compgen -G ".whl/*.whl" >/dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/fvkv-site .whl/*.whl && \
        export PYTHONPATH="/tmp/fvkv-site:${PYTHONPATH:-}"
fi
python3 -c "import fvkv.kernels" 2>/dev/null || python3 -m pip install -q --no-build-isolation --no-deps -e . \
    || echo "warning: could not install fvkv (editable)"
export STREAMVGGT_SRC="${STREAMVGGT_SRC:-$PWD/.third_party/src}"
export PYTHONPATH="$STREAMVGGT_SRC:${PYTHONPATH:-}"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm --format=csv,noheader
python3 -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
case "${1:-tests}" in
    tests)
        # SIGINT at the time limit: pytest then still prints the failures it has seen, with tracebacks; -v
        # names every case, so a cut run says which ones ran.
        # shellcheck disable=SC2086
        FVKV_STREAMVGGT_FULL=1 timeout --signal=INT --kill-after=30 "${TESTS_TIMEOUT:-360}" \
            python3 -m pytest -v -rfEs --tb=short -k "not test_interpreter" \
            ${TEST_FILES:-tests/test_kernels_*.py tests/test_cache_gpu.py tests/test_streamvggt_real.py} 2>&1 \
            | tee "$out/gpu_tests.log"
        ;;
    kernels)
        # shellcheck disable=SC2086
        timeout "${BENCH_TIMEOUT:-300}" python3 benchmarks/bench_kernels.py --out "$out" ${KERNEL_ARGS:-} 2>&1 \
            | tee "$out/bench_kernels.log"
        ;;
    stream)
        # shellcheck disable=SC2086
        timeout "${BENCH_TIMEOUT:-560}" python3 benchmarks/bench_stream.py --all --frames "${FRAMES:-1000}" \
            --modes "${MODES:-unbounded,fifo,nocache,fvkv-torch,fvkv-triton,fvkv-graph,sdpa,soak}" \
            --out-dir "$out" ${STREAM_ARGS:-} 2>&1 | tee "$out/bench_stream.log"
        ;;
    *) echo "usage: $0 tests|kernels|stream"; exit 2 ;;
esac
