#!/usr/bin/env bash
# The GPU checks and benchmarks of one device session, run from the repository root of a GPU machine.
#   bash benchmarks/run_gpu.sh tests    GPU tests: kernels, cache (sync-free, CUDA graph), StreamVGGT full size
#   bash benchmarks/run_gpu.sh kernels  kernel microbenchmarks (benchmarks/bench_kernels.py)
#   bash benchmarks/run_gpu.sh stream   end-to-end benchmark (benchmarks/bench_stream.py)
#   bash benchmarks/run_gpu.sh baseline the peers' baseline tool in the same run (BASELINE, BASELINE_MODES)
#   bash benchmarks/run_gpu.sh all      all four in that order, each under its own time limit (one device call)
#   bash benchmarks/run_gpu.sh quick    the headline checks in about 4 minutes, for a call with little device time
#                                       left: the CUDA-graph and sync-free tests, end_frame/paged/update timings
#                                       without torch.compile, and the stream modes the targets compare
#   bash benchmarks/run_gpu.sh dense    48 ViT-L blocks, eager vs torch.compile, as CUDA graphs (bench_dense.py)
#   bash benchmarks/run_gpu.sh user     what users run, in about 8.5 minutes: the full model through stream()
#                                       (README options, no anchors, dense parts compiled), StreamVGGT's own loop
#                                       (unbounded, FIFO) and today's aggregator + camera graph (stream, 255 s),
#                                       then the dense layers (dense, 250 s); each part under its own limit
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
# Logs are named as the benchmarks name their results: <what>_<card>_<date> (docs/benchmarks.md).
tag="$(python3 benchmarks/_common.py tag)"
run() {
case "$1" in
    tests)
        # SIGINT at the time limit: pytest then still prints the failures it has seen, with tracebacks; -v
        # names every case, so a cut run says which ones ran.
        # shellcheck disable=SC2086
        FVKV_STREAMVGGT_FULL=1 timeout --signal=INT --kill-after=30 "${TESTS_TIMEOUT:-360}" \
            python3 -m pytest -v -rfEs --tb=short -k "not test_interpreter" \
            ${TEST_FILES:-tests/test_kernels_*.py tests/test_cache_gpu.py tests/test_streamvggt_real.py} 2>&1 \
            | tee "$out/gpu_tests_$tag.log"
        ;;
    kernels)
        # shellcheck disable=SC2086
        timeout "${BENCH_TIMEOUT:-300}" python3 benchmarks/bench_kernels.py --out "$out" ${KERNEL_ARGS:-} 2>&1 \
            | tee "$out/bench_kernels_$tag.log"
        ;;
    stream)
        # shellcheck disable=SC2086
        # M = 24 as the peers' figures (the baseline tool's --M 24); the user part's STREAM_ARGS give the README's 16.
        timeout "${BENCH_TIMEOUT:-560}" python3 benchmarks/bench_stream.py --all --frames "${FRAMES:-1000}" \
            --modes "${MODES:-unbounded,fifo,nocache,fvkv-torch,fvkv-triton,fvkv-graph,sdpa,soak}" \
            --mid-capacity 24 --out-dir "$out" ${STREAM_ARGS:-} 2>&1 | tee "$out/bench_stream_$tag.log"
        # A run cut by the limit leaves its finished modes as part files: merge them into the CSV/JSON/PNG.
        if compgen -G "$out/stream_*.part.json" >/dev/null; then
            python3 benchmarks/bench_stream.py --all --combine --plot --out-dir "$out"
        fi
        ;;
    dense)
        # shellcheck disable=SC2086
        timeout "${BENCH_TIMEOUT:-300}" python3 benchmarks/bench_dense.py --all --out-dir "$out" \
            --variants "${DENSE_VARIANTS:-eager,default,max-autotune,eager-bf16w,default-bf16w,default-stack}" \
            ${DENSE_ARGS:-} 2>&1 | tee "$out/bench_dense_$tag.log"
        # A run cut by the limit leaves its finished variants as part files: merge them.
        if compgen -G "$out/dense_*.part.json" >/dev/null; then
            python3 benchmarks/bench_dense.py --combine --out-dir "$out"
        fi
        ;;
    baseline)
        # The peers' figures on this card: the baseline tool the issues quote, copied to .third_party/tools/.
        tool="${BASELINE:-.third_party/tools/baseline_streamvggt.py}"
        if [ ! -f "$tool" ]; then echo "no baseline tool at $tool"; return 0; fi
        export INFINITEVGGT_SRC="${INFINITEVGGT_SRC:-$PWD/.third_party/infinite/src}"
        for mode in ${BASELINE_MODES:-fifo infinite}; do
            timeout "${BASELINE_TIMEOUT:-120}" python3 "$tool" --mode "$mode" --frames "${BASELINE_FRAMES:-110}" \
                --M 24 --profile_at 60 2>"$out/baseline_${mode}_$tag.err" | tee "$out/baseline_${mode}_$tag.jsonl"
        done
        ;;
    *) echo "usage: $0 tests|kernels|stream|dense|baseline|all|quick|user"; exit 2 ;;
esac
}
# "all" and "quick" are one device call's sequence (tests, kernels, stream; the baseline too for "all") with
# their own defaults; each is overridden by the variable of the same name set in the environment.
graph_test=tests/test_streamvggt_adapter.py::test_cuda_graph_stream_equals_eager_through_warmup_and_eviction
case "${1:-tests}" in
    all)
        # Priority order; the limits add up to about 590 s with the set-up.
        # Tests first: the cases no GPU run has reached yet, then the rest.
        : "${TESTS_TIMEOUT:=130}" "${TEST_FILES:=$graph_test tests/test_cache_gpu.py tests/test_kernels_paged.py \
tests/test_kernels_cosine_distance.py tests/test_streamvggt_real.py tests/test_kernels_segment_mean.py}"
        : "${KERNELS_TIMEOUT:=110}" "${KERNEL_ARGS:=--plot --budget-s 40}"
        # The modes in priority order: a run cut by its limit loses the last ones.
        # fvkv-graph runs FRAMES (2000: the peak-memory target); the other modes stop at their caps.
        : "${STREAM_TIMEOUT:=260}" "${FRAMES:=2000}" \
            "${MODES:=fvkv-graph,fifo,unbounded,nocache,sdpa,soak,fvkv-triton,fvkv-torch,fvkv-graph-torch}" \
            "${STREAM_ARGS:=--plot --unbounded-cap 105 --fifo-cap 110 --triton-cap 150 --torch-cap 40 --graph-torch-cap 150 --soak-frames 5000}"
        : "${BASELINE_TIMEOUT:=35}"
        ;;
    quick)
        # The parts a target or a never-run GPU case depends on, most telling first; no baseline tool, no compile.
        : "${TESTS_TIMEOUT:=60}" "${TEST_FILES:=$graph_test tests/test_cache_gpu.py}"
        : "${KERNELS_TIMEOUT:=45}" \
            "${KERNEL_ARGS:=--ops end_frame,paged_gather,update --providers torch,triton,torch-graph,triton-graph --plot}"
        : "${STREAM_TIMEOUT:=130}" "${FRAMES:=1000}" "${MODES:=fvkv-graph,fifo,nocache,sdpa,unbounded}" \
            "${STREAM_ARGS:=--plot --unbounded-cap 101 --fifo-cap 101}"
        ;;
    user)
        # In priority order: the README example and the unbounded loop (the 12x target), no anchors, today's graph
        # path (the 0.7x target), the compiled dense parts, the FIFO reference; every
        # mode stops at its own limit and keeps the frames it ran. 255 + 250 s: with the set-up within 540 s.
        : "${STREAM_TIMEOUT:=255}" "${FRAMES:=300}" \
            "${MODES:=full-fvkv-anchors,full-unbounded,full-fvkv,fvkv-graph,full-fvkv-uncompiled,full-fifo}" \
            "${STREAM_ARGS:=--plot --unbounded-cap 105 --fifo-cap 100 --mode-timeout 70 --mid-capacity 16}"
        : "${DENSE_TIMEOUT:=250}" "${DENSE_ARGS:=--variant-timeout 90}"
        BENCH_TIMEOUT="$STREAM_TIMEOUT" run stream
        BENCH_TIMEOUT="$DENSE_TIMEOUT" run dense
        exit
        ;;
    *)
        run "${1:-tests}"
        exit
        ;;
esac
run tests
BENCH_TIMEOUT="$KERNELS_TIMEOUT" run kernels
BENCH_TIMEOUT="$STREAM_TIMEOUT" run stream
if [ "$1" = all ]; then run baseline; fi
