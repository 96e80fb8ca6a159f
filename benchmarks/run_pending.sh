#!/usr/bin/env bash
# The GPU runs that no device call has finished yet, in priority order, for one call of about 9 minutes. Each
# part has its own time limit and writes under $OUT (default benchmarks/results). Run from the repository root
# (or a snapshot of it); StreamVGGT's public src/ at STREAMVGGT_SRC (default .third_party/src).
# The 2026-12-19 H200 call ran drift, tests (cut after 52 cases), attention, user, lanes and lingbot. The
# default now: the GPU tests it did not reach (tests_rest, the adapter's fp32 pool-kernel test first), then the
# full model and the lanes with attention="auto" as it runs once the pool kernel is its default (user_pool:
# beside today's auto in the same run; lanes_pool). A second call: PARTS="lingbot_bench churn"; a third:
# PARTS="sweep dense". Every part stays runnable by name (PARTS="drift tests ...").
set -u
# The device returns at most 8 files from $OUT: every result goes under $WORK, packed into $OUT/results.tgz after
# each part (so a part that runs out of time loses only itself).
DEST="${OUT:-benchmarks/results}"
WORK="${WORK:-/tmp/fvkv_pending}"
mkdir -p "$DEST" "$WORK"
OUT="$WORK"
pack() { tar -czf "$DEST/results.tgz" -C "$WORK" . ; }
export STREAMVGGT_SRC="${STREAMVGGT_SRC:-$PWD/.third_party/src}"
LINGBOT_SRC="${LINGBOT_SRC:-$PWD/.third_party/lingbot-map}"
export PYTHONPATH="$STREAMVGGT_SRC:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
python3 -m pip install -q --no-build-isolation --no-deps -e . >$OUT/pip.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm --format=csv,noheader | tee $OUT/gpu.txt
python3 -c "import torch,triton;print('torch',torch.__version__,'triton',triton.__version__)" | tee -a $OUT/gpu.txt
t0=$(date +%s)
BUDGET_S="${BUDGET_S:-540}"  # the whole call's seconds after set-up; each part gets at most its cap of what is left
# PARTS: which parts run, in this file's order (see the header for the default).
PARTS="${PARTS:-tests_rest user_pool lanes_pool}"
# part NAME CAP LOG command...: run command (time-limited to min(CAP, left)) into $OUT/LOG, pack, print its tail.
part() {
  local name=$1 cap=$2 log=$3; shift 3
  case " $PARTS " in *" $name "*) ;; *) return ;; esac
  local left=$(( BUDGET_S - ($(date +%s) - t0) ))
  if [ $left -lt 30 ]; then echo "$name skipped: ${left}s left"; return; fi
  timeout --signal=INT -k 10 $(( left < cap ? left : cap )) "$@" > "$OUT/$log" 2>&1
  pack; echo "$name done $(( $(date +%s) - t0 ))s"; tail -14 "$OUT/$log"
}
part drift 200 drift.log python3 -m fvkv drift --random-weights --frames 64 --mid-capacity 16 --out $OUT/drift --no-progress
part tests 115 tests.log env FVKV_STREAMVGGT_FULL=1 python3 -m pytest -q -rfEs --tb=short -k "not test_interpreter" \
  tests/test_replay_with_anchors.py tests/test_adapter_pool_attention.py tests/test_stream_many.py \
  tests/test_kernels_pool_attention.py tests/test_cache_gpu.py tests/test_streamvggt_adapter.py \
  tests/test_streamvggt_real.py
# -v names every case, so a run cut at its limit still says which cases ran.
part tests_rest 170 tests_rest.log env FVKV_STREAMVGGT_FULL=1 python3 -m pytest -v -rfEs --tb=short \
  -k "not test_interpreter" tests/test_adapter_pool_attention.py tests/test_kernels_pool_attention.py \
  tests/test_cache_gpu.py tests/test_streamvggt_adapter.py tests/test_streamvggt_real.py
part gpu_quick 90 gpu_quick.log env FVKV_STREAMVGGT_FULL=1 python3 -m pytest -q -rfEs --tb=short \
  -k "not test_interpreter" tests/test_cache_gpu.py tests/test_replay_with_anchors.py tests/test_streamvggt_blocks.py
part gpu_perf 200 gpu_perf.log env FVKV_STREAMVGGT_FULL=1 python3 -m pytest -q -rfEs --tb=short \
  -k "not test_interpreter" tests/test_adapter_pool_attention.py tests/test_stream_many.py \
  tests/test_stream_many_bench.py tests/test_streamvggt_real.py tests/test_streamvggt_adapter.py
part readme 260 readme.log python3 benchmarks/bench_stream.py --all --frames 110 \
  --modes full-fvkv-anchors,full-fvkv,full-unbounded --unbounded-cap 102 --mode-timeout 120 --out-dir $OUT/readme
part frame 230 frame.log python3 benchmarks/bench_frame.py --sections parts,numerics --out-dir $OUT/frame
# frame_b8: the same parts at 8 lanes (one batched step), for the lanes target's budget by part.
part frame_b8 150 frame_b8.log python3 benchmarks/bench_frame.py --sections parts --batch 8 --out-dir $OUT/frame_b8
part replay 120 replay.log python3 benchmarks/bench_frame.py --sections replay --out-dir $OUT/replay
# main at 4bbf404 (the baseline) on this card, in this run: its tree in .base/ (git archive 4bbf404), carried.
if [ -d .base ]; then
  part base 150 base.log bash -c "cd .base && python3 -m pip install -q --no-build-isolation --no-deps -e . && \
    python3 benchmarks/bench_stream.py --all --frames 70 --modes full-fvkv-anchors,full-fvkv --auto-pool-kernel \
    --mode-timeout 60 --out-dir $OUT/base; cd .. && python3 -m pip install -q --no-build-isolation --no-deps -e ."
fi
part frame_bf16 120 frame_bf16.log python3 benchmarks/bench_frame.py --sections parts --heads-dtype bf16 \
  --out-dir $OUT/frame_bf16
part frame_compile 260 frame_compile.log python3 benchmarks/bench_frame.py --sections compile --out-dir $OUT/compile
part sweep 60 sweep.log python3 benchmarks/bench_attention.py --batch 1,2,4,8 --providers triton --sweep \
  --sweep-tiles 1 --rep-ms 20 --out $OUT
# sweep_wide: the whole Hopper tile grid, each config at num_splits' own choice (retuning tile_config).
part sweep_wide 330 sweep_wide.log python3 benchmarks/bench_attention.py --batch 1,4,8 --providers triton --sweep \
  --sweep-grid wide --sweep-splits auto --rep-ms 15 --out $OUT
# kernels_gpu: the fused kernels' GPU cases (segment_mean, end_frame, fresh state, pool attention).
part kernels_gpu 120 kernels_gpu.log python3 -m pytest -q -rfEs --tb=short -m gpu tests/test_kernels_segment_mean.py \
  tests/test_kernels_end_frame.py tests/test_kernels_fresh_state.py tests/test_kernels_pool_attention.py \
  tests/test_read_ahead.py tests/test_serve.py
part attention 70 attn.log python3 benchmarks/bench_attention.py --batch 1,2,4,8 --rep-ms 40 --out $OUT
part user 125 user.log env OUT=$OUT STREAM_TIMEOUT=120 FRAMES=130 MODES=full-fvkv-anchors,full-unbounded,full-fvkv \
  STREAM_ARGS="--unbounded-cap 102 --mode-timeout 50" bash benchmarks/run_gpu.sh stream
# user_pool: the README's example and no anchors, with today's auto (SDPA) and with the pool kernel's auto rule.
part user_pool 100 user_pool.log env OUT=$OUT/user_sdpa FRAMES=100 MODES=full-fvkv-anchors,full-fvkv \
  STREAM_ARGS="--mode-timeout 45" bash benchmarks/run_gpu.sh stream
part user_pool 100 user_pool_kernel.log env OUT=$OUT/user_pool FRAMES=100 \
  MODES=full-fvkv-anchors,full-fvkv STREAM_ARGS="--mode-timeout 45 --auto-pool-kernel" bash benchmarks/run_gpu.sh stream
part lanes_pool 110 lanes_pool.log python3 benchmarks/bench_lanes.py --lanes 1,4,8 --frames 60 --skip-steps 20 \
  --no-stream-baseline --auto-pool-kernel --out-dir $OUT/lanes_pool
# churn: 2,000 steps of 4 lanes that 56 sources of 10-300 frames join and leave (memory every 50 steps; 3 sources
# against their solo runs).
part churn 260 churn.log python3 benchmarks/bench_lanes.py --lanes 1 --frames 10 --skip-steps 2 --no-stream-baseline \
  --auto-pool-kernel --churn-steps 2000 --churn-lanes 4 --churn-sources 56 --check-sources 3 --out-dir $OUT/churn
part lanes 180 lanes.log python3 benchmarks/bench_lanes.py --lanes 1,4,8 --frames 60 --skip-steps 20 \
  --no-stream-baseline --out-dir $OUT
# LingBot-Map (issue 20): its GPU tests, the CUDA-graph replay among them, when its checkout was carried.
if [ -d "$LINGBOT_SRC" ]; then
  part lingbot 200 lingbot.log env PYTHONPATH="$LINGBOT_SRC:$PYTHONPATH" python3 -m pytest -q -rfEs --tb=short \
    tests/test_lingbot_map_gpu.py
  part lingbot_bench 300 lingbot_bench.log env PYTHONPATH="$LINGBOT_SRC:$PYTHONPATH" python3 benchmarks/bench_lingbot.py \
    --frames "${LINGBOT_FRAMES:-1000}" --modes "${LINGBOT_MODES:-sdpa,fvkv,fvkv-graph}" --out-dir $OUT
fi
part dense 200 dense.log python3 benchmarks/bench_dense.py --all --variants eager,eager-bf16w,default \
  --variant-timeout 60 --out-dir $OUT
