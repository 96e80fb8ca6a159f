#!/usr/bin/env bash
# LingBot-Map on one GPU in one device call (8 minutes at most): fvkv against LingBot-Map's fastest path.
#   bash benchmarks/run_lingbot_gpu.sh           full size, on the GPU
#   bash benchmarks/run_lingbot_gpu.sh --tiny    (or LINGBOT_TINY=1) every step at a tiny size, anywhere: the
#                                                 rehearsal of the GPU call (the GPU tests then skip)
# Steps, each under its own time limit, all output under ${OUT:-benchmarks/results}:
#   1. fvkv (editable, no dependencies) where it does not import; FlashInfer 0.3.1.post1 from its carried
#      sdist .whl/flashinfer_python-0.3.1.post1.tar.gz into /tmp/fi (its kernels JIT-compile with the
#      machine's nvcc at first use; the 0.7 wheels need packages the GPU machine lacks);
#   2. LingBot-Map's GPU tests (tests/test_lingbot_map_gpu.py: fvkv against its FlashInfer path, the
#      replay against the eager stream without anchors; the rest (fp32 and bf16 against its SDPA path,
#      the replay with anchors) passed on 2026-12-19: TESTS_K="" runs them too), $TESTS_TIMEOUT s;
#   3. benchmarks/bench_lingbot.py at 378x504 without the point head (what LingBot-Map's gct_profile.py
#      measures): flashinfer-compiled (its --compile), fvkv-graph-compiled, fvkv-graph (today), sdpa (its SDPA
#      path), $FRAMES frames each (default 1000; the 150-frame figures are the same runs' first 150 frames),
#      each mode stopped (between frames) after $MODE_BUDGET s, build and compile included, and all of them
#      within what is left of $TOTAL_BUDGET; results rewritten after every mode (sdpa, last, is the one cut:
#      its 1000-frame figure is on record, 174.4 ms; a second call with TESTS=0 MODES=fvkv-graph,sdpa runs
#      what a first one cut);
#   4. if 35 s are left, fvkv-graph-compiled again for 150 frames with inductor's cache warm (frame 1 warm).
# Needs LingBot-Map's source at .third_party/lingbot-map (lingbot_map/ and gct_profile.py are enough).
set -uo pipefail
out="${OUT:-benchmarks/results}"
mkdir -p "$out"
tiny=0
if [[ "${1:-}" == "--tiny" || "${LINGBOT_TINY:-0}" == "1" ]]; then tiny=1; fi
total="${TOTAL_BUDGET:-480}"  # seconds for the whole script; the device call allows 600
left() { echo $((total - SECONDS)); }

python3 -c "import fvkv.integrations" 2>/dev/null || python3 -m pip install -q --no-build-isolation --no-deps -e . \
    || echo "warning: could not install fvkv (editable)"
sdist=.whl/flashinfer_python-0.3.1.post1.tar.gz
if ! python3 -c "import flashinfer" 2>/dev/null && [[ -f "$sdist" ]]; then
    if timeout 180 python3 -m pip install --no-deps --no-build-isolation --target /tmp/fi "$sdist" \
        >"$out/flashinfer_install.log" 2>&1; then
        export PYTHONPATH="/tmp/fi:${PYTHONPATH:-}"
    else
        echo "FlashInfer did not install from $sdist (tail of $out/flashinfer_install.log):"
        tail -n 5 "$out/flashinfer_install.log"
    fi
fi
export PYTHONPATH="$PWD/.third_party/lingbot-map:$PWD:${PYTHONPATH:-}"
{
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
    python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, \
torch.cuda.get_device_name() if torch.cuda.is_available() else 'cpu')"
    python3 -c "import triton; print('triton', triton.__version__)" 2>/dev/null || echo "triton absent"
    python3 -c "import flashinfer; print('flashinfer', flashinfer.__version__)" 2>&1 | tail -n 1
    python3 -c "import lingbot_map; print('lingbot_map imports')" 2>&1 | tail -n 1
} | tee "$out/lingbot_env.txt"
echo "setup: ${SECONDS}s"

# 2. tests (SIGINT at the limit: pytest still reports what it saw; -v names every case); TESTS=0 skips them
if [[ "${TESTS:-1}" != "0" ]]; then
    timeout --signal=INT --kill-after=20 "${TESTS_TIMEOUT:-60}" \
        python3 -m pytest -v -rfEs --tb=short -p no:cacheprovider -k "${TESTS_K-flashinfer or no_anchors}" \
        tests/test_lingbot_map_gpu.py 2>&1 \
        | tee "$out/lingbot_gpu_tests.log" | tail -n 15
fi
echo "tests: ${SECONDS}s"

# 3. the benchmark
if [[ "$tiny" == 1 ]]; then
    bench=(--tiny --frames "${FRAMES:-5}")
    budget="${MODE_BUDGET:-0}"
else
    bench=(--frames "${FRAMES:-1000}" --height 378 --width 504 --no-point-head)
    budget="${MODE_BUDGET:-210}"
fi
# LingBot-Map's fastest path first: its cost grows with the stream (its special tokens), fvkv's does not, so
# it is the one that must reach frame 1000
modes="${MODES:-flashinfer-compiled,fvkv-graph-compiled,fvkv-graph,sdpa}"
limit=$(($(left) - 10))  # the warm-cache run takes what is left, if anything
if ((limit > 60)); then
    # the bench stops its modes itself (--total-budget-s); the timeout is a safety net 20 s behind it
    timeout --kill-after=10 $((limit + 20)) python3 benchmarks/bench_lingbot.py "${bench[@]}" --modes "$modes" \
        --time-budget-s "$budget" --total-budget-s "$limit" --out-dir "$out" 2>&1 | tee "$out/lingbot_bench.log" | grep -v "^ " | cut -c1-600
else
    echo "no time left for the benchmark (${SECONDS}s used of ${total}s)"
fi
echo "bench: ${SECONDS}s"

# 4. frame 1 with inductor's cache warm (the run above filled it)
limit=$(($(left) - 5))
if ((limit > 35)); then
    mkdir -p "$out/warm_cache"
    warm=("${bench[@]}")
    [[ "$tiny" == 1 ]] || warm=(--frames 150 --height 378 --width 504 --no-point-head)
    timeout --kill-after=5 $((limit + 10)) python3 benchmarks/bench_lingbot.py "${warm[@]}" \
        --modes fvkv-graph-compiled --time-budget-s "$limit" \
        --out-dir "$out/warm_cache" 2>&1 | tee "$out/warm_cache/lingbot_bench.log" | grep -v "^ " | cut -c1-600
else
    echo "no time left for the warm-cache run (${SECONDS}s used of ${total}s)"
fi
echo "done: ${SECONDS}s"
