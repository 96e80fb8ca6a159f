#!/usr/bin/env bash
# One device call of about 9.5 minutes for what the 2026-12-22 changes need measured, in priority order:
#   kernels  the GPU cases of the pool kernel (its log-sum-exp output among them) and of the read-ahead;
#   lingbot  LingBot-Map's bf16 and replay GPU tests, then its fastest own path (FlashInfer + its compile) and
#            fvkv's default (compiled replay, the pool kernel on the pool tier) over $LINGBOT_FRAMES frames;
#   readme   the README example through stream() (read-ahead on), fvkv without anchors, StreamVGGT's own loop;
#   readme_heads  the README example with the DPT heads compiled (bench_stream --compile-heads);
#   serve    fvkv serve with the full model (random weights), 8 sessions, beside stream_many in the same run;
#   lanes    stream_many at 1 / 4 / 8 lanes (the lanes' frames through the pinned batch upload);
#   frame_b8 the replayed frame by part at 8 lanes (what the lanes target's budget goes to);
#   heads    the frame by part at 1 and 8 lanes with the DPT heads compiled (bench_frame --compile-heads) and not;
#   replay   the README frame replayed from device-resident frames, with its kernel timeline and top kernels;
#   sweep    the pool kernel's wide tile sweep.
# STEPS picks them and their order (default "kernels lingbot readme"); each runs under its own cap of what
# BUDGET_S leaves.
# Everything is written under $WORK and packed into $OUT/results.tgz after every step (the device returns at
# most 8 files). Needs .third_party/src (StreamVGGT) and .third_party/lingbot-map, .whl (FlashInfer's sdist).
set -u
DEST="${OUT:-benchmarks/results}"
WORK="${WORK:-/tmp/fvkv_call}"
mkdir -p "$DEST" "$WORK"
pack() { tar -czf "$DEST/results.tgz" --exclude='./.pack_*' -C "$WORK" . ; }
STEPS="${STEPS:-kernels lingbot readme}"
BUDGET_S="${BUDGET_S:-560}"
t0=$(date +%s)
left() { echo $(( BUDGET_S - ($(date +%s) - t0) )); }
cap() { local l; l=$(left); echo $(( l < $1 ? l : $1 )); }
# pending NAME PART CAP: run_pending.sh's PART with its files under $WORK/NAME (its own pack goes to a scratch dir).
pending() {
  local files="$WORK/$1" scratch="$WORK/.pack_$1"
  WORK="$files" OUT="$scratch" PARTS="$2" BUDGET_S="$(cap "$3")" bash benchmarks/run_pending.sh >"$WORK/$1.log" 2>&1
  rm -rf "$scratch"; pack
}

python3 -m pip install -q --no-build-isolation --no-deps -e . >"$WORK/pip.log" 2>&1
{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader
  python3 -c "import torch,triton;print('torch',torch.__version__,'triton',triton.__version__)"; } >"$WORK/gpu.txt" 2>&1
# the serve extra, from wheels carried in .whl/serve (the device machine reaches no package index)
python3 -c "import starlette, uvicorn, websockets" 2>/dev/null || python3 -m pip install -q --no-index \
  --find-links .whl/serve starlette uvicorn websockets >"$WORK/serve_pip.log" 2>&1

step_kernels() {
  (( $(left) > 60 )) || { echo "kernels skipped: $(left)s left"; return; }
  pending kernels kernels_gpu 100; tail -6 "$WORK/kernels.log"
}
step_lingbot() {
  (( $(left) > 120 )) || { echo "lingbot skipped: $(left)s left"; return; }
  OUT="$WORK/lingbot" TOTAL_BUDGET="$(cap 380)" TESTS_K="bf16" TESTS_TIMEOUT="${LINGBOT_TESTS_S:-75}" \
    MODES="flashinfer-compiled,fvkv-graph-compiled" FRAMES="${LINGBOT_FRAMES:-1000}" MODE_BUDGET=150 \
    bash benchmarks/run_lingbot_gpu.sh >"$WORK/lingbot.log" 2>&1
  pack; grep -v "^ " "$WORK/lingbot.log" | tail -12 | cut -c1-400
}
step_readme() {
  (( $(left) > 90 )) || { echo "readme skipped: $(left)s left"; return; }
  # the README example (read-ahead on) and StreamVGGT's own loop to frame 102, in one run (README_MODES adds
  # full-fvkv, the same without anchors)
  mkdir -p "$WORK/readme"
  timeout --signal=INT -k 10 "$(cap 200)" env PYTHONPATH="$PWD/.third_party/src:${PYTHONPATH:-}" \
    python3 benchmarks/bench_stream.py --all --frames 110 --modes "${README_MODES:-full-fvkv-anchors,full-unbounded}" \
    --unbounded-cap 102 --mode-timeout 110 --out-dir "$WORK/readme" >"$WORK/readme.log" 2>&1
  pack; tail -6 "$WORK/readme.log" | cut -c1-600
}
step_readme_heads() {
  (( $(left) > 90 )) || { echo "readme_heads skipped: $(left)s left"; return; }
  # the README example again with the DPT heads compiled (step.COMPILE_HEADS), in the same run as readme's
  mkdir -p "$WORK/readme_heads"
  timeout --signal=INT -k 10 "$(cap 120)" env PYTHONPATH="$PWD/.third_party/src:${PYTHONPATH:-}" \
    python3 benchmarks/bench_stream.py --all --frames 110 --modes full-fvkv-anchors --compile-heads \
    --mode-timeout 110 --out-dir "$WORK/readme_heads" >"$WORK/readme_heads.log" 2>&1
  pack; tail -4 "$WORK/readme_heads.log" | cut -c1-600
}
step_serve() {
  (( $(left) > 90 )) || { echo "serve skipped: $(left)s left"; return; }
  mkdir -p "$WORK/serve"
  timeout --signal=INT -k 10 "$(cap 200)" env PYTHONPATH="$PWD/.third_party/src:${PYTHONPATH:-}" \
    python3 benchmarks/bench_serve.py --sessions 8 --frames 40 --cuda-graph --timeout 170 \
    --out "$WORK/serve/serve.json" >"$WORK/serve.log" 2>&1
  pack; tail -8 "$WORK/serve.log"
}
step_lanes() {
  (( $(left) > 90 )) || { echo "lanes skipped: $(left)s left"; return; }
  pending lanes lanes 150; tail -10 "$WORK/lanes.log"
}
step_frame_b8() {
  (( $(left) > 90 )) || { echo "frame_b8 skipped: $(left)s left"; return; }
  pending frame_b8 frame_b8 150; tail -16 "$WORK/frame_b8.log"
}
step_heads() {
  (( $(left) > 90 )) || { echo "heads skipped: $(left)s left"; return; }
  # the frame by part with the DPT heads compiled and without, in one run: at 1 lane, then at 8
  mkdir -p "$WORK/heads"
  for lanes in 1 8; do
    for flag in "" "--compile-heads"; do
      (( $(left) > 40 )) || break
      name="b${lanes}${flag:+_compiled}"
      timeout --signal=INT -k 10 "$(cap 90)" env PYTHONPATH="$PWD/.third_party/src:${PYTHONPATH:-}" \
        python3 benchmarks/bench_frame.py --sections parts --batch "$lanes" $flag \
        --out-dir "$WORK/heads/$name" >"$WORK/heads/$name.log" 2>&1
      grep -o '"part": "[a-z_]*", "ms": [0-9.]*' "$WORK/heads/$name.log" | tr '\n' ' ' | sed "s/^/$name: /"; echo
    done
  done
  pack
}
step_replay() {
  (( $(left) > 60 )) || { echo "replay skipped: $(left)s left"; return; }
  pending replay replay 120; tail -12 "$WORK/replay.log"
}
step_sweep() {
  (( $(left) > 90 )) || { echo "sweep skipped: $(left)s left"; return; }
  pending sweep sweep_wide 330; tail -8 "$WORK/sweep.log"
}

for name in $STEPS; do
  if declare -F "step_$name" >/dev/null; then "step_$name"; else echo "unknown step: $name"; fi
done
echo "done in $(( $(date +%s) - t0 ))s"
