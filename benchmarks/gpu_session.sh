#!/usr/bin/env bash
# Every GPU check and benchmark of the package, in device calls of under 10 minutes each
# (device time is scarce; the first Triton compiles of a fresh machine take minutes):
#   bash benchmarks/gpu_session.sh check    # GPU tests (every paper shape, fp32 + bf16) + whole-model checks
#   bash benchmarks/gpu_session.sh bench    # kernel benchmarks -> $OUT/*.json (copy into benchmarks/results/)
#   bash benchmarks/gpu_session.sh all      # check (shards in parallel: they warm Triton's cache) + the
#                                           # window-attention benchmark + e2e of all six models + a profile
#   bash benchmarks/gpu_session.sh run3     # e2e, window-attention benchmark, cascade + correlation GPU tests, a short sweep,
#                                           # the correlation backward's variants, profile
#   bash benchmarks/gpu_session.sh short    # run3's kernels + the PatchmatchNet builds, for a call of ~7 minutes
#   bash benchmarks/gpu_session.sh mini     # six attention cases, the PatchmatchNet builds in fp32, the sweep: ~5 minutes
#   bash benchmarks/gpu_session.sh tiny     # mini without the sweep: ~4 minutes
#   bash benchmarks/gpu_session.sh wa-debug # run 3's window-attention fault: blocking launch, compute-sanitizer, every case
#   bash benchmarks/gpu_session.sh split    # the attention kernels' query / head split: sweep + CostFormer-PatchmatchNet e2e
#   bash benchmarks/gpu_session.sh blocks   # the fused attention / MLP blocks per layer shape and launch variant
#   bash benchmarks/gpu_session.sh ncu      # Nsight Compute: occupancy and stalls of the attention kernels
#   bash benchmarks/gpu_session.sh close    # issues 5 and 6: the GPU tests in fp32 + bf16, correlation, e2e, the row-wise kernels
#   bash benchmarks/gpu_session.sh e2e-defaults  # the measured kernel mix end to end (vs tile kernels), the whole-model
#                                           # GPU check, the attention GPU tests, each block variant alone (the fault)
#   bash benchmarks/gpu_session.sh first    # session 25, one call: the untested GPU paths' tests, e2e (+ the one-kernel
#                                           # depth-aware layer), embedding grids
#   bash benchmarks/gpu_session.sh second   # then: the rest of first's tests, e2e with the measured embedding launches, MLP rows
#   bash benchmarks/gpu_session.sh third    # then: e2e with the correlation rule off, packed row tiles, one-kernel layers
#   bash benchmarks/gpu_session.sh fourth   # then: e2e with whole-window keys in bf16, 4 / 16 row programs per SM
#   bash benchmarks/gpu_session.sh next     # after session 24: embedding grids, e2e with the correlation rule and without
#   bash benchmarks/gpu_session.sh next2    # then: the CUDA-graph inference and block GPU tests, the row-wise MLP per layer
#   bash benchmarks/gpu_session.sh wa-fault # session 24's bf16 fault of the GPU paper-shape tests: every case alone, sanitizer
#   bash benchmarks/gpu_session.sh wa2      # window attention vs the fixed eager, the row-wise sweep, e2e with rows
#   bash benchmarks/gpu_session.sh corr     # the correlation benchmark + the measured auto table
#   bash benchmarks/gpu_session.sh last     # the headline cases only, for a call of about 4 minutes
#   bash benchmarks/gpu_session.sh e2e      # end-to-end inference / training-step benchmark
#   bash benchmarks/gpu_session.sh train [MIN]  # PatchmatchNet + CostFormer-PatchmatchNet trained at 640x512,
#                                           # batch 4, seeds 0 and 1 side by side for MIN minutes (default 4);
#                                           # results JSON and seed 0's weights to $OUT
# Each step has its own time limit, so one slow step cannot take the others' time. Logs and
# JSON land in $OUT (at most 8 files come back from the device machine). The correlation benchmark
# also writes the measured backend order (auto_table.json: copy it to costformer/ops/).
set -u
part=${1:-check}
OUT=${OUT:-gpu-out}
export PYTHONUNBUFFERED=1
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.used,memory.total,clocks.sm --format=csv,noheader
python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name(0))"
if pip install --no-deps --no-build-isolation -q -e . > "$OUT/setup.log" 2>&1; then rm -f "$OUT/setup.log"  # 8 files come back at most
else echo "pip install -e . failed:"; tail -20 "$OUT/setup.log"; fi
pack_logs() {  # more than 8 files in $OUT: the logs go into one archive so that the JSON all comes back
  [ "$(find "$OUT" -maxdepth 1 -type f | wc -l)" -le 8 ] && return
  (cd "$OUT" && shopt -s nullglob && logs=(./*.log ./*.txt) && tar czf logs.tar.gz "${logs[@]}" && rm -f "${logs[@]}")
}
trap pack_logs EXIT
step() {  # step LIMIT CMD...: CMD under a time limit of LIMIT seconds (0: skipped)
  local limit=$1; shift
  if [ "$limit" -le 0 ]; then echo "=== skipped: $*"; return 0; fi
  echo "=== $* (limit ${limit}s)"; local t0=$SECONDS; timeout "$limit" "$@"; echo "=== rc=$? in $((SECONDS - t0))s"; }
check_parallel() {  # GPU tests in three processes at once (compiles are CPU-bound; 16 cores)
  local limit=$1
  ( step "$limit" python -m pytest -q -m gpu tests/test_window_attention_triton.py > "$OUT/check_wa.log" 2>&1 ) &
  ( step "$limit" python -m pytest -q -rf --tb=short -m gpu tests/test_transformer_block.py tests/test_correlation_fused.py > "$OUT/check_corr.log" 2>&1 ) &
  ( { step "$limit" python -m pytest -q -rf --tb=short -m gpu tests/test_cascade_models.py
      step "$limit" python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320
      [ -n "${CHECK_BF16:-}" ] && step "$limit" python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320 --bf16
    } > "$OUT/check_model.log" 2>&1 ) &
  wait
  cat "$OUT/check_wa.log" "$OUT/check_corr.log" "$OUT/check_model.log" > "$OUT/check.log"
  rm -f "$OUT/check_wa.log" "$OUT/check_corr.log" "$OUT/check_model.log"
  grep -E "passed|failed|error|rc=|depth" "$OUT/check.log" | tail -30
}
rows_summary() {  # the row-wise sweep ranked against the default launch; the raw lines where the step was cut before its JSON
  grep -E "FAILED|rc=" "$OUT/rows.log"
  if [ -f "$OUT/window_attention_rows.json" ]; then python benchmarks/tables.py "$OUT/window_attention_rows.json" | cut -c1-150
  else grep -E "^sweep" "$OUT/rows.log" | sed -e "s/'dtype': 'torch\.//" | cut -c1-170 | tail -60; fi
}
e2e_backbones() {  # e2e_backbones LIMIT: PatchmatchNet and CostFormer-PatchmatchNet inference, eager / fused, fp32 / bf16
  step "$1" python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
    --variants eager,eager+fold,fused+fold,fused+fold/bf16 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
  grep -E " ms|rc=|Error" "$OUT/e2e.log" | tail -12
}
e2e_rows() {  # e2e_rows LIMIT LIMIT_PACKED [VARIANTS]: CostFormer-PatchmatchNet with the row-wise attention kernels,
  # padded then packed tiles
  local name limit pack variants=${3:-eager,eager+fold,fused+fold,fused+fold/bf16}
  for name in rows packed; do
    if [ "$name" = rows ]; then limit=$1 pack=0; else limit=$2 pack=1; fi
    step "$limit" env COSTFORMER_WA_BLOCK=rows COSTFORMER_WA_FWD=rows COSTFORMER_WA_ROWS_PACK=$pack python benchmarks/bench_e2e.py \
      --bf16 --reps 10 --models costformer-patchmatchnet --train-models "" --variants "$variants" \
      --out "$OUT/e2e_$name.json" > "$OUT/e2e_$name.log" 2>&1
    echo "$name:"; grep -E " ms|rc=|Error" "$OUT/e2e_$name.log" | tail -8
  done
}
case "$part" in
  check)
    check_parallel 330
    ;;
  bench)
    step 300 python benchmarks/bench_window_attention.py --quick --sweep --budget-s 200 --out "$OUT/window_attention.json" 2>&1 | tail -45
    step 220 python benchmarks/bench_correlation.py --quick --compile fp32 --out "$OUT/correlation.json" \
      --write-auto costformer/ops/auto_table.json 2>&1 | tail -30
    cp costformer/ops/auto_table.json "$OUT/" 2>/dev/null
    ;;
  all)  # everything still unmeasured, in one call of under 10 minutes
    # time limits of the four parts: bash gpu_session.sh all [check wa e2e profile] (default 165 145 200 35;
    # run 2 needed ~135 s for the attention benchmark and cut the e2e at 180 s)
    check_parallel "${2:-165}"
    step "${3:-145}" python benchmarks/bench_window_attention.py --quick --budget-s $(( ${3:-145} * 3 / 5 )) --out "$OUT/window_attention.json" > "$OUT/bench.log" 2>&1
    step "${4:-200}" python benchmarks/bench_e2e.py --bf16 --reps 10 --train-reps 5 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    step "${5:-35}" python benchmarks/profile_model.py --model costformer-patchmatchnet --rows 40 --out "$OUT/prof.txt" > /dev/null 2>&1
    grep -E "^(infer|train|large)|FAILED|rc=|totals|  infer|  train" "$OUT/bench.log" | cut -c1-230 | tail -60
    grep -E "ms|rc=|Error" "$OUT/e2e.log" | tail -40
    ;;
  run3)  # after the constexpr-geometry / dense-bias kernels: the headline numbers first, in one call
    # limits: bash gpu_session.sh run3 [e2e wa check sweep corr profile] (default 160 110 100 45 60 20)
    step "${2:-160}" python benchmarks/bench_e2e.py --bf16 --reps 10 --train-reps 5 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E "ms|rc=|Error" "$OUT/e2e.log" | tail -40
    step "${3:-110}" python benchmarks/bench_window_attention.py --quick --budget-s $(( ${3:-110} * 3 / 5 )) --out "$OUT/window_attention.json" > "$OUT/bench.log" 2>&1
    grep -E "^(infer|train|large)|FAILED|rc=|totals|  infer|  train" "$OUT/bench.log" | cut -c1-230 | tail -60
    { step "${4:-100}" python -m pytest -q -rf --tb=short -m gpu tests/test_cascade_models.py tests/test_correlation_fused.py
      step 45 python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320
    } > "$OUT/check.log" 2>&1
    grep -E "passed|failed|Error|error|rc=|depth|assert" "$OUT/check.log" | tail -30
    step "${5:-45}" python benchmarks/bench_window_attention.py --sweep-only --sweep-cases infer1152x864/rdact_s1_D8/damsa1_shift \
      --out "$OUT/window_attention_sweep.json" > "$OUT/sweep.log" 2>&1
    grep -E "^sweep" "$OUT/sweep.log" | cut -c1-200 | tail -40
    # the CUDA correlation backward's variants (COSTFORMER_CORR_BWD: plain / split / cl), fp32
    step "${6:-60}" python benchmarks/bench_correlation.py --quick --compile none --dtypes float32 --skip triton \
      --cases pmn_stage3_D32,pmn_stage1,cas_stage2 --out "$OUT/correlation_bwd.json" > "$OUT/corr.log" 2>&1
    grep -E "cuda|rc=|Error" "$OUT/corr.log" | tail -20
    step "${7:-20}" python benchmarks/profile_model.py --model costformer-patchmatchnet --rows 40 --out "$OUT/prof.txt" > /dev/null 2>&1
    ;;
  short)  # run3 for a call of about 7 minutes: the kernels first, then the two PatchmatchNet builds
    step 120 python benchmarks/bench_window_attention.py --quick --budget-s 60 --out "$OUT/window_attention.json" > "$OUT/bench.log" 2>&1
    grep -E "^(infer|large)|FAILED|rc=|totals|  infer" "$OUT/bench.log" | cut -c1-230 | tail -60
    step 130 python benchmarks/bench_e2e.py --bf16 --reps 10 --train-reps 5 --models patchmatchnet,costformer-patchmatchnet \
      --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E "ms|rc=|Error" "$OUT/e2e.log" | tail -30
    step 60 python benchmarks/bench_window_attention.py --sweep-only --sweep-cases infer1152x864/rdact_s1_D8/damsa1_shift \
      --out "$OUT/window_attention_sweep.json" > "$OUT/sweep.log" 2>&1
    grep -E "^sweep" "$OUT/sweep.log" | cut -c1-200 | tail -40
    step 90 python -m pytest -q -rf --tb=short -m gpu tests/test_cascade_models.py > "$OUT/check.log" 2>&1
    grep -E "passed|failed|Error|rc=|assert" "$OUT/check.log" | tail -20
    ;;
  mini|tiny)  # the least that tells whether the fifth session's kernels pay: about 5 minutes (tiny: no sweep, ~4)
    step 100 python benchmarks/bench_window_attention.py --budget-s 30 --out "$OUT/window_attention.json" \
      --only infer1152x864/rdact_s1_D8/damsa1_shift,infer1152x864/rdact_s1_D8/damsa2,infer1152x864/rrt_s1_D8_E8,infer1152x864/rrt_s3_D32_E64_shift,infer1152x864/rdact_s3_D48/damsa1,large/20000win_2x7x7_1x8 \
      > "$OUT/bench.log" 2>&1
    grep -E "^(infer|large)|FAILED|rc=" "$OUT/bench.log" | cut -c1-230 | tail -20
    step 100 python benchmarks/bench_e2e.py --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
      --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E "ms|rc=|Error" "$OUT/e2e.log" | tail -20
    [ "$part" = tiny ] && exit 0
    step 60 python benchmarks/bench_window_attention.py --sweep-only --sweep-cases infer1152x864/rdact_s1_D8/damsa1_shift \
      --out "$OUT/window_attention_sweep.json" > "$OUT/sweep.log" 2>&1
    grep -E "^sweep" "$OUT/sweep.log" | cut -c1-200 | tail -40
    ;;
  wa-debug)  # run 3's fault (bf16, shifted 2x7x7, RDACT stage 3 D48): which kernel, where, and every other case
    # limits: bash gpu_session.sh wa-debug [blocking sanitizer all bench tests] (default 60 150 200 0 0)
    c=infer1152x864/rdact_s3_D48/damsa1_shift
    step "${2:-60}" env CUDA_LAUNCH_BLOCKING=1 python benchmarks/check_wa_case.py --case $c --dtype bfloat16 > "$OUT/blocking.log" 2>&1
    grep -vE "^\s*(File|\^)" "$OUT/blocking.log" | tail -12 | cut -c1-300
    step "${3:-150}" compute-sanitizer --print-limit 4 --show-backtrace device python benchmarks/check_wa_case.py --case $c \
      --dtype bfloat16 > "$OUT/sanitizer.log" 2>&1
    grep -E "Invalid|at |by thread|Address|ok|ERROR SUMMARY|rc=" "$OUT/sanitizer.log" | head -30 | cut -c1-300
    t_end=$(( SECONDS + ${4:-200} )); after=""
    while [ $SECONDS -lt $t_end ]; do  # every case, a new process after each fault
      timeout $(( t_end - SECONDS )) python benchmarks/check_wa_case.py --all ${after:+--after $after} >> "$OUT/all.log" 2>&1
      rc=$?; [ $rc -ne 3 ] && break
      after=$(grep "^FAIL" "$OUT/all.log" | tail -1 | cut -d' ' -f2)
    done
    grep -E "^(FAIL|BAD|ALL)" "$OUT/all.log" | cut -c1-260 | tail -40; grep -c "^OK" "$OUT/all.log"
    [ "${5:-0}" -gt 0 ] && step "$5" python benchmarks/bench_window_attention.py --quick --budget-s $(( $5 * 3 / 5 )) \
      --out "$OUT/window_attention.json" > "$OUT/bench.log" 2>&1
    if [ "${6:-0}" -gt 0 ]; then  # the attention GPU tests (odd shapes, masks, the 16-bit guard)
      step "$6" python -m pytest -q -x -rf --tb=short -m gpu tests/test_window_attention_triton.py \
        > "$OUT/tests.log" 2>&1; grep -E "passed|failed|Error|rc=|assert" "$OUT/tests.log" | tail -15 | cut -c1-300
    fi
    ;;
  split)  # the query-chunk / head split of the attention kernels: the sweep at RDACT stages 1 and 3, then
    # CostFormer-PatchmatchNet's inference with the attention block's split (1, 2) and keys (chunk, window, small), one process each
    # limits: bash gpu_session.sh split [sweep e2e-each] (default 70 45)
    step "${2:-70}" python benchmarks/bench_window_attention.py --sweep-only --sweep-fwd-only \
      --sweep-cases infer1152x864/rdact_s3_D48/damsa1_shift,infer1152x864/rdact_s1_D8/damsa1_shift,infer1152x864/rrt_s3_D32_E64_shift \
      --out "$OUT/window_attention_split.json" > "$OUT/split_sweep.log" 2>&1
    grep -E "^sweep" "$OUT/split_sweep.log" | cut -c1-200 | tail -40
    for cfg in ${SPLIT_CFGS:-1,chunk 2,chunk 1,window 1,small}; do  # the first also in bf16 (the weight-cast cache)
      qs=${cfg%,*}; kv=${cfg#*,}; bf=""; [ "$cfg" = "1,chunk" ] && bf="--bf16"
      step "${3:-45}" env COSTFORMER_WA_BLOCK_QSPLIT=$qs COSTFORMER_WA_BLOCK_KV=$kv python benchmarks/bench_e2e.py --reps 10 \
        --models costformer-patchmatchnet --train-models "" --variants eager,eager+fold,fused+fold,fused+fold/bf16 $bf \
        --out "$OUT/e2e_block_${qs}_$kv.json" > "$OUT/e2e_split.log" 2>&1
      echo "block_qsplit=$qs block_kv=$kv"; grep -E " ms|rc=|Error" "$OUT/e2e_split.log" | tail -6
    done
    ;;
  blocks)  # the fused attention / MLP blocks per layer shape (bench_blocks.py), the launch variants included;
    # Triton's compiles are warmed first in 8 processes (CPU-bound), then one timed process
    # limits: bash gpu_session.sh blocks [warm timed] (default 150 200); BLOCK_VARIANT_CASES narrows the variants
    names=$(python -c "import sys; sys.path[:0] = ['benchmarks']; from bench_blocks import block_cases; print(' '.join(c['name'] for c in block_cases()))")
    for i in 0 1 2 3 4 5 6 7; do
      grp=$(echo $names | tr ' ' '\n' | awk -v i=$i 'NR % 8 == i' | paste -sd, -)
      [ -n "$grp" ] && ( timeout "${2:-150}" python benchmarks/bench_blocks.py --once --variants --mlp --only "$grp" \
        ${BLOCK_VARIANT_CASES:+--variant-cases $BLOCK_VARIANT_CASES} > "$OUT/blocks_warm_$i.log" 2>&1 ) &
    done
    t0=$SECONDS; wait; echo "=== warm-up in $((SECONDS - t0))s"; grep -h -E "Error|FAILED" "$OUT"/blocks_warm_*.log | head -5
    cat "$OUT"/blocks_warm_*.log > "$OUT/blocks_warm.log"; rm -f "$OUT"/blocks_warm_*.log
    step "${3:-200}" python benchmarks/bench_blocks.py --variants --mlp --budget-s $(( ${3:-200} * 4 / 5 )) \
      ${BLOCK_VARIANT_CASES:+--variant-cases $BLOCK_VARIANT_CASES} --write-table "$OUT/block_launch_table.json" \
      --out "$OUT/blocks.json" > "$OUT/blocks.log" 2>&1
    grep -E "^(infer|per forward)|Error|rc=" "$OUT/blocks.log" | cut -c1-330 | tail -60
    ;;
  ncu)  # Nsight Compute on one launch of each attention kernel (occupancy, stalls, throughput) at two paper shapes
    # limits: bash gpu_session.sh ncu [limit] (default 150)
    sec="--section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats --section SchedulerStats"
    step "${2:-150}" ncu --clock-control none $sec -k "regex:_fwd_kernel|_bwd_kernel|_dbias_kernel" \
      python benchmarks/check_wa_case.py --case infer1152x864/rdact_s1_D8/damsa1_shift --dtype float32 > "$OUT/ncu_wa.txt" 2>&1
    step "${2:-150}" ncu --clock-control none $sec -k "regex:_attn_block_kernel|_mlp_block_kernel" python benchmarks/bench_blocks.py \
      --once --mlp --dtypes float32 --only infer1152x864/rdact_s3_D48/damsa1_shift,infer1152x864/rrt_s1_D8_E8_shift,infer1152x864/rrt_s3_D32_E64_shift \
      > "$OUT/ncu_block.txt" 2>&1
    [ -n "${NCU_CORR:-1}" ] && step "${2:-150}" ncu --clock-control none $sec -k "regex:corr_fwd_kernel|corr_bwd_kernel" --launch-count 3 \
      python benchmarks/bench_correlation.py --quick --compile none --skip triton --dtypes float32 --cases pmn_stage3_D32,pmn_stage1 \
      > "$OUT/ncu_corr.txt" 2>&1
    grep -h -E "^  [_a-z]+kernel|Duration|Registers Per|Achieved Occupancy|Theoretical Occupancy|Warp Cycles Per Issued|Compute \(SM\) Throughput|Memory Throughput|Block Limit|stalled|Issue Slots Busy" \
      "$OUT/ncu_wa.txt" "$OUT/ncu_block.txt" "$OUT/ncu_corr.txt" | cut -c1-200 | head -120
    ;;
  run5)  # the eleventh session's first call: GPU tests (beside the block warm-up), the blocks in fp32 and bf16,
    # the attention kernels' instruction mix, PatchmatchNet against CostFormer graphed, the correlation forward modes
    # limits: bash gpu_session.sh run5 [tests blocks ncu e2e corr] (default 150 140 60 110 70)
    bc=infer1152x864/rdact_s3_D48/damsa1_shift,infer1152x864/rdact_s2_D16/damsa1_shift,infer1152x864/rdact_s1_D8/damsa1_shift,infer1152x864/rdact_s3_D48/damsa2_shift,infer1152x864/rrt_s3_D32_E64_shift,infer1152x864/rrt_s2_D16_E16_shift,infer1152x864/rrt_s1_D8_E8_shift
    ( step "${2:-150}" python -m pytest -q -rf --tb=short -m gpu tests/test_window_attention_triton.py \
        tests/test_transformer_block.py tests/test_correlation_fused.py > "$OUT/tests.log" 2>&1 ) &
    i=0; for c in ${bc//,/ }; do
      ( timeout 100 python benchmarks/bench_blocks.py --once --variants --mlp --only "$c" > "$OUT/warm_$i.log" 2>&1 ) & i=$((i+1))
    done
    wait; cat "$OUT"/warm_*.log > "$OUT/blocks_warm.log"; rm -f "$OUT"/warm_*.log
    grep -E "passed|failed|rc=|Error|assert" "$OUT/tests.log" | tail -12 | cut -c1-300
    step "${3:-140}" python benchmarks/bench_blocks.py --variants --mlp --only "$bc" --budget-s $(( ${3:-140} * 4 / 5 )) \
      --write-table "$OUT/block_launch_table.json" --out "$OUT/blocks.json" > "$OUT/blocks.log" 2>&1
    grep -E "^(infer|per forward)|Error|rc=" "$OUT/blocks.log" | cut -c1-400 | tail -20
    # instruction mix per opcode of the forward kernel and the attention block (RDACT stage 3, shifted 2x7x7)
    m="--metrics sass__inst_executed_per_opcode,smsp__inst_executed.sum,sm__pipe_alu_cycles_active.avg.pct_of_peak_sustained_active,sm__pipe_fma_cycles_active.avg.pct_of_peak_sustained_active,sm__inst_executed_pipe_lsu.avg.pct_of_peak_sustained_active,smsp__inst_executed_pipe_xu.avg.pct_of_peak_sustained_active,sm__pipe_tensor_cycles_active.avg.pct_of_peak_sustained_active,l1tex__data_pipe_lsu_wavefronts_mem_shared.sum,smsp__average_warp_latency_issue_stalled_barrier,smsp__average_warp_latency_issue_stalled_short_scoreboard,smsp__average_warp_latency_issue_stalled_long_scoreboard,smsp__average_warp_latency_issue_stalled_mio_throttle,smsp__average_warp_latency_issue_stalled_math_pipe_throttle,smsp__average_warp_latency_issue_stalled_wait"
    step "${4:-60}" ncu --clock-control none $m --print-metric-instances values -k "regex:_fwd_kernel|_attn_block_kernel" --launch-count 3 \
      python benchmarks/bench_blocks.py --once --dtypes float32 --only infer1152x864/rdact_s3_D48/damsa1_shift > "$OUT/ncu_mix.txt" 2>&1
    step 30 ncu --clock-control none $m --print-metric-instances values -k "regex:_fwd_kernel" --launch-count 1 \
      python benchmarks/check_wa_case.py --case infer1152x864/rdact_s3_D48/damsa1_shift --dtype float32 >> "$OUT/ncu_mix.txt" 2>&1
    grep -E "^  [_a-z]+kernel|inst_executed|pct|stalled|wavefronts" "$OUT/ncu_mix.txt" | cut -c1-600 | head -40
    e2e_backbones "${5:-110}"
    step "${6:-70}" python benchmarks/bench_correlation.py --quick --compile none --cases pmn_stage1,pmn_stage2,pmn_stage3_D32,cas_stage1 \
      --bwd-modes "" --out "$OUT/correlation.json" > "$OUT/corr.log" 2>&1
    grep -E "^(pmn|cas)|FAILED|rc=|card" "$OUT/corr.log" | cut -c1-260 | tail -20
    ;;
  close)  # what issues 5 and 6 still need, tests first: the GPU tests of every paper / benchmark shape in fp32 and bf16
    # (three processes at once; they also build the CUDA extension and warm Triton's cache), then the correlation
    # forward + backward (CUDA against eager; Triton was slower at every shape in run 1), the PatchmatchNet builds end to end,
    # the window attention against the eager reference (re-measured: before the twenty-second session the reference
    # copied its masks from the host on every call, which inflated every eager time), the row-wise sweep and
    # CostFormer with the row-wise kernels
    # limits: bash gpu_session.sh close [tests corr e2e wa sweep e2e-rows e2e-packed] (default 140 60 90 90 80 45 45)
    ( step "${2:-140}" python -m pytest -q -rf --tb=line -m gpu tests/test_window_attention_triton.py \
        -k "paper_shapes or 16bit or deterministic" > "$OUT/check_wa.log" 2>&1 ) &
    ( step "${2:-140}" python -m pytest -q -rf --tb=line -m gpu tests/test_correlation_fused.py tests/test_transformer_block.py \
        > "$OUT/check_corr.log" 2>&1 ) &
    ( { step "${2:-140}" python -m pytest -q -rf --tb=line -m gpu tests/test_cascade_models.py
        step 45 python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320
        step 45 python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320 --bf16
      } > "$OUT/check_model.log" 2>&1 ) &
    wait
    for f in check_wa check_corr check_model; do echo "--- $f"; grep -E "passed|failed|FAILED|skipped|rror|rc=|depth|grad" "$OUT/$f.log" | cut -c1-400 | tail -10; done
    step "${3:-60}" python benchmarks/bench_correlation.py --quick --compile none --dtypes float32 --skip triton --cases pmn_stage1,pmn_stage3_D32,cas_stage1 \
      --out "$OUT/correlation.json" > "$OUT/corr.log" 2>&1
    grep -E "^(pmn|cas)|FAILED|rc=|card" "$OUT/corr.log" | cut -c1-260 | tail -16
    e2e_backbones "${4:-90}"
    wa=infer1152x864/rdact_s3_D48/damsa1_shift,infer1152x864/rdact_s1_D8/damsa1_shift,large/20000win_2x7x7_1x8,infer1152x864/rrt_s3_D32_E64_shift
    step "${5:-90}" python benchmarks/bench_window_attention.py --only "$wa" --compile-cases infer1152x864/rdact_s3_D48/damsa1_shift \
      --flex-cases infer1152x864/rrt_s3_D32_E64_shift --budget-s $(( ${5:-90} * 2 / 3 )) --out "$OUT/window_attention.json" > "$OUT/wa.log" 2>&1
    grep -E "^(infer|large)|FAILED|rc=" "$OUT/wa.log" | cut -c1-330 | tail -10
    rc=infer1152x864/rdact_s3_D48/damsa1_shift,large/20000win_2x7x7_1x8,infer1152x864/rrt_s3_D32_E64_shift,infer1152x864/rdact_s1_D8/damsa2_shift
    step "${6:-80}" python benchmarks/bench_window_attention.py --sweep-only --sweep-rows-only --sweep-cases "$rc" \
      --out "$OUT/window_attention_rows.json" > "$OUT/rows.log" 2>&1
    rows_summary
    e2e_rows "${7:-45}" "${8:-45}"
    ;;
  e2e-defaults)  # after the twenty-third session: PatchmatchNet and CostFormer-PatchmatchNet with the measured kernel mix
    # (costformer/ops/launch_defaults.py) against the tile kernels everywhere, the whole-model GPU check in fp32 and bf16,
    # the window-attention GPU tests with the row-wise defaults, then each block-kernel launch variant alone on a 2x7x7
    # layer with blocking launches (run 5's bench_blocks.py fault)
    # limits: bash gpu_session.sh e2e-defaults [e2e e2e-tiles check tests variants] (default 60 50 100 120 120)
    step "${2:-60}" python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
      --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_defaults.json" > "$OUT/e2e_defaults.log" 2>&1
    grep -E " ms|over_pmn_time|rc=|Error" "$OUT/e2e_defaults.log" | tail -12
    step "${3:-50}" env COSTFORMER_WA_DEFAULTS=tiles python benchmarks/bench_e2e.py --bf16 --reps 10 --models costformer-patchmatchnet \
      --train-models "" --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_tiles.json" > "$OUT/e2e_tiles.log" 2>&1
    grep -E " ms|rc=|Error" "$OUT/e2e_tiles.log" | tail -6
    { step "${4:-100}" python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320
      step "${4:-100}" python benchmarks/check_model_backends.py --backend auto --device cuda --height 256 --width 320 --bf16
    } > "$OUT/check_model.log" 2>&1
    tail -6 "$OUT/check_model.log"
    step "${5:-120}" python -m pytest -q -rf --tb=line -m gpu tests/test_window_attention_triton.py -k "paper_shapes or 16bit" \
      > "$OUT/check_wa.log" 2>&1
    grep -E "passed|failed|FAILED|rc=" "$OUT/check_wa.log" | tail -6
    nv=$(python benchmarks/check_block_variant.py --list | wc -l)
    ( for v in $(seq 0 $((nv - 1))); do for d in float32 bfloat16; do echo "$d $v"; done; done ) | \
      CUDA_LAUNCH_BLOCKING=1 timeout "${6:-120}" xargs -P 8 -L 1 sh -c 'timeout 60 python benchmarks/check_block_variant.py \
        --case infer1152x864/rdact_s1_D8/damsa1_shift --dtype $0 --variant $1 2>&1 | grep -E "^(OK|FAULT)" | head -1' \
      > "$OUT/block_variants.txt"
    sort "$OUT/block_variants.txt" | cut -c1-200
    ;;
  first)  # session 25, for one call when machines are scarce: the GPU tests of the code no GPU has run yet (the CUDA-graph
    # inference, the patch embedding / head, the row-wise MLP, the one-kernel depth-aware layer), then PatchmatchNet and
    # CostFormer-PatchmatchNet end to end with the defaults, CostFormer-PatchmatchNet with the one-kernel layers
    # (COSTFORMER_FUSED_LAYER=depth: RDACT's; =1: the RRT's of up to 16 channels too), the embeddings' grids in fp32
    # limits: bash gpu_session.sh first [tests e2e e2e-layer(each) ln] (default 150 150 80 60)
    step "${2:-150}" python -m pytest -q -rf --tb=short -m gpu tests/test_graphed.py tests/test_transformer_block.py \
      tests/test_transformer_layer.py > "$OUT/check_graphed.log" 2>&1
    grep -E "passed|failed|FAILED|rc=" "$OUT/check_graphed.log" | tail -6
    step "${3:-150}" python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
      --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E " ms|rc=|Error" "$OUT/e2e.log" | tail -10
    for mode in depth 1; do
      step "${4:-80}" env COSTFORMER_FUSED_LAYER=$mode python benchmarks/bench_e2e.py --bf16 --reps 10 --models costformer-patchmatchnet \
        --train-models "" --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_layer_$mode.json" > "$OUT/e2e_layer_$mode.log" 2>&1
      echo "COSTFORMER_FUSED_LAYER=$mode:"; grep -E " ms|rc=|Error" "$OUT/e2e_layer_$mode.log" | tail -6
    done
    step "${5:-60}" python benchmarks/bench_linear_norm.py --out "$OUT/linear_norm.json" > "$OUT/ln.log" 2>&1
    grep -E "^(embed|norm|patch)|per forward|Error|rc=" "$OUT/ln.log" | cut -c1-250 | tail -30
    ;;
  second)  # session 25's second call: the GPU tests first cut by first's time limit (the one-kernel layers, the patch
    # ops and the row-wise MLP), then end to end with the measured embedding launches (64 rows, per-batch grid) against
    # the old ones (32 rows, flat grid) and with the row-wise MLP (COSTFORMER_MLP=rows)
    # limits: bash gpu_session.sh second [tests e2e e2e-old-ln e2e-mlp-rows] (default 150 150 60 60)
    step "${2:-150}" python -m pytest -q -rf --tb=short -m gpu tests/test_transformer_layer.py \
      "tests/test_transformer_block.py::test_gpu_patch_embed_head_and_mlp_rows" > "$OUT/check_layer.log" 2>&1
    grep -E "passed|failed|FAILED|rc=" "$OUT/check_layer.log" | tail -6
    step "${3:-150}" python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
      --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E " ms|rc=|Error" "$OUT/e2e.log" | tail -10
    step "${4:-60}" env COSTFORMER_LN_BM=32 COSTFORMER_LN_GRID=flat python benchmarks/bench_e2e.py --bf16 --reps 10 \
      --models costformer-patchmatchnet --train-models "" --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_old_ln.json" \
      > "$OUT/e2e_old_ln.log" 2>&1
    echo "old embedding launches:"; grep -E " ms|rc=|Error" "$OUT/e2e_old_ln.log" | tail -6
    step "${5:-60}" env COSTFORMER_MLP=rows python benchmarks/bench_e2e.py --bf16 --reps 10 --models costformer-patchmatchnet \
      --train-models "" --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_mlp_rows.json" > "$OUT/e2e_mlp_rows.log" 2>&1
    echo "COSTFORMER_MLP=rows:"; grep -E " ms|rc=|Error" "$OUT/e2e_mlp_rows.log" | tail -6
    ;;
  third)  # session 25's third call: PatchmatchNet and CostFormer-PatchmatchNet with the defaults, then CostFormer-PatchmatchNet
    # with the per-group correlation forward everywhere (COSTFORMER_CORR_FWD=group: the all-groups rule untimed end to
    # end), with packed row-wise tiles (COSTFORMER_WA_ROWS_PACK=1) and with the one-kernel layers (COSTFORMER_FUSED_LAYER=1)
    # limits: bash gpu_session.sh third [e2e each-variant] (default 150 45)
    step "${2:-150}" python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
      --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E "graph|rc=|Error" "$OUT/e2e.log" | tail -6
    for var in COSTFORMER_CORR_FWD=group COSTFORMER_WA_ROWS_PACK=1 COSTFORMER_FUSED_LAYER=1; do
      name=$(echo "$var" | tr 'A-Z=' 'a-z_')
      step "${3:-45}" env "$var" python benchmarks/bench_e2e.py --bf16 --reps 10 --models costformer-patchmatchnet --train-models "" \
        --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_$name.json" > "$OUT/e2e_$name.log" 2>&1
      echo "$var:"; grep -E "graph|rc=|Error" "$OUT/e2e_$name.log" | tail -3
    done
    ;;
  fourth)  # session 25's fourth call (warm machine): CostFormer-PatchmatchNet with the defaults, then with the tile block's
    # whole-window keys in bf16 too (COSTFORMER_WA_BLOCK_KV=window: fp32's default, 16-bit untimed) and with 4 and 16
    # persistent row-wise programs per SM (COSTFORMER_WA_ROWS_PER_SM; default 8)
    # limits: bash gpu_session.sh fourth [each-variant] (default 45)
    for var in COSTFORMER_FUSED_LAYER=0 COSTFORMER_WA_BLOCK_KV=window COSTFORMER_WA_ROWS_PER_SM=4 COSTFORMER_WA_ROWS_PER_SM=16; do
      name=$(echo "$var" | tr 'A-Z=' 'a-z_')
      step "${2:-45}" env "$var" python benchmarks/bench_e2e.py --bf16 --reps 10 --models costformer-patchmatchnet --train-models "" \
        --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_$name.json" > "$OUT/e2e_$name.log" 2>&1
      echo "$var:"; grep -E "graph|rc=|Error" "$OUT/e2e_$name.log" | tail -3
    done
    ;;
  next)  # after the twenty-fourth session: the embeddings' and heads' launch grids (bench_linear_norm.py, fp32 and bf16),
    # then PatchmatchNet and CostFormer-PatchmatchNet end to end with the measured all-groups correlation rule, the same
    # with the per-group forward everywhere (COSTFORMER_CORR_FWD=group) and with the per-batch embedding grid
    # limits: bash gpu_session.sh next [ln e2e e2e-group e2e-lngrid] (default 90 150 80 80); next2 follows
    { step "${2:-90}" python benchmarks/bench_linear_norm.py --compile --out "$OUT/linear_norm.json"
      step "${2:-90}" python benchmarks/bench_linear_norm.py --bf16 --out "$OUT/linear_norm_bf16.json"
    } > "$OUT/ln.log" 2>&1
    grep -E "^(embed|norm)|per forward|Error|rc=" "$OUT/ln.log" | cut -c1-250 | tail -40
    step "${3:-150}" python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet --train-models "" \
      --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    grep -E " ms|rc=|Error" "$OUT/e2e.log" | tail -10
    step "${4:-80}" env COSTFORMER_CORR_FWD=group python benchmarks/bench_e2e.py --bf16 --reps 10 --models patchmatchnet,costformer-patchmatchnet \
      --train-models "" --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_corr_group.json" > "$OUT/e2e_corr_group.log" 2>&1
    grep -E " ms|rc=|Error" "$OUT/e2e_corr_group.log" | tail -10
    step "${5:-80}" env COSTFORMER_LN_GRID=batch python benchmarks/bench_e2e.py --bf16 --reps 10 --models costformer-patchmatchnet \
      --train-models "" --variants fused+fold,fused+fold/bf16 --out "$OUT/e2e_ln_batch.json" > "$OUT/e2e_ln_batch.log" 2>&1
    grep -E " ms|rc=|Error" "$OUT/e2e_ln_batch.log" | tail -6
    ;;
  next2)  # after next: the GPU tests of GraphedInference (costformer infer's CUDA graphs) and of the patch embedding /
    # head, then the fused blocks per layer with the row-wise MLP beside the tile one (mlp_fused_graph / mlp_rows_graph)
    # limits: bash gpu_session.sh next2 [tests blocks-mlp] (default 120 200)
    step "${2:-120}" python -m pytest -q -rf --tb=short -m gpu tests/test_graphed.py tests/test_transformer_block.py \
      > "$OUT/check_graphed.log" 2>&1
    grep -E "passed|failed|FAILED|rc=" "$OUT/check_graphed.log" | tail -6
    step "${3:-200}" python benchmarks/bench_blocks.py --mlp --compile-cases "" --out "$OUT/blocks_mlp.json" > "$OUT/blocks_mlp.log" 2>&1
    grep -E "^(infer|per forward)|Error|rc=" "$OUT/blocks_mlp.log" | cut -c1-300 | tail -40
    ;;
  wa-fault)  # session 24: test_gpu_paper_shapes[bf16-rows] and [bf16-default] hit an illegal address (fp32 passed):
    # every paper case alone in bf16 under blocking launches (row-wise kernels everywhere, the default mix; the test's
    # transposed incoming gradient and a contiguous one), then the test itself in one process, then compute-sanitizer
    # on the first faulting case. limits: bash gpu_session.sh wa-fault [cases test sanitizer] (default 240 150 150)
    lim_san=${4:-150}
    names=$(python -c "import sys; sys.path.insert(0, 'benchmarks'); from bench_window_attention import paper_cases
print(' '.join(c['name'] for c in paper_cases(include_large=False)))")
    ( for c in $names; do for i in "rows transposed" "default transposed" "rows contiguous"; do echo "$c $i"; done; done ) | \
      CUDA_LAUNCH_BLOCKING=1 timeout "${2:-240}" xargs -P 12 -L 1 sh -c 'timeout 100 python benchmarks/check_wa_case.py \
        --case $0 --dtype bfloat16 --impl $1 --grad-layout $2 --verdict 2>&1 | grep -E "^(OK|BAD|FAULT)" | head -1' \
      > "$OUT/wa_fault.txt"
    echo "cases run: $(wc -l < "$OUT/wa_fault.txt") of $(( $(echo $names | wc -w) * 3 ))"
    grep -vE "^OK" "$OUT/wa_fault.txt" | sort | cut -c1-300
    step "${3:-150}" env CUDA_LAUNCH_BLOCKING=1 python -m pytest -q -x -rf --tb=short -m gpu tests/test_window_attention_triton.py \
      -k "paper_shapes and bf16 and rows" > "$OUT/test_rows.log" 2>&1
    grep -E "passed|failed|Error|error|rdact|rrt" "$OUT/test_rows.log" | head -12 | cut -c1-300
    first=$(grep -E "^FAULT" "$OUT/wa_fault.txt" | sort | head -1)
    if [ -n "$first" ]; then
      set -- $first
      step "$lim_san" compute-sanitizer --print-limit 4 --show-backtrace device python benchmarks/check_wa_case.py --case "$2" \
        --dtype bfloat16 --impl "$4" --grad-layout "$5" --verdict > "$OUT/sanitizer.log" 2>&1
      grep -E "Invalid|at |by thread|Address|OK|FAULT|ERROR SUMMARY|rc=" "$OUT/sanitizer.log" | head -30 | cut -c1-300
    fi
    ;;
  wa2)  # after close: the window attention against the fixed eager reference (its JSON), the row-wise sweep with the
    # large problem first, CostFormer-PatchmatchNet with the row-wise kernels, fused variants only (graphed too)
    # limits: bash gpu_session.sh wa2 [wa sweep e2e-rows e2e-packed] (default 110 150 50 50)
    wa=infer1152x864/rdact_s3_D48/damsa1_shift,infer1152x864/rdact_s1_D8/damsa1_shift,large/20000win_2x7x7_1x8,infer1152x864/rrt_s3_D32_E64_shift,large/20000win_2x7x7_2x32
    step "${2:-110}" python benchmarks/bench_window_attention.py --only "$wa" --compile-cases infer1152x864/rdact_s3_D48/damsa1_shift \
      --flex-cases infer1152x864/rrt_s3_D32_E64_shift --budget-s $(( ${2:-110} * 2 / 3 )) --out "$OUT/window_attention.json" > "$OUT/wa.log" 2>&1
    grep -E "^(infer|large)|FAILED|rc=" "$OUT/wa.log" | cut -c1-330 | tail -10
    rc=large/20000win_2x7x7_1x8,large/20000win_2x7x7_2x32,infer1152x864/rdact_s1_D8/damsa1_shift,infer1152x864/rrt_s1_D8_E8_shift
    step "${3:-150}" python benchmarks/bench_window_attention.py --sweep-only --sweep-rows-only --sweep-cases "$rc" \
      --out "$OUT/window_attention_rows.json" > "$OUT/rows.log" 2>&1
    rows_summary
    e2e_rows "${4:-50}" "${5:-50}" fused+fold,fused+fold/bf16
    ;;
  rows)  # the row-wise forward / backward against the default launch (sweep, errors against it), PatchmatchNet and
    # CostFormer e2e, CostFormer with the row-wise kernels (padded, then packed tiles); the blocks' variants if asked
    # limits: bash gpu_session.sh rows [sweep e2e e2e-rows e2e-packed blocks tests corr corr-tests]
    # (default 150 100 70 70 0 60 45 60)
    rc=infer1152x864/rdact_s3_D48/damsa1_shift,large/20000win_2x7x7_1x8,infer1152x864/rrt_s3_D32_E64_shift,infer1152x864/rdact_s1_D8/damsa2_shift,infer1152x864/rrt_s1_D8_E8_shift
    step "${2:-150}" python benchmarks/bench_window_attention.py --sweep-only --sweep-rows-only --sweep-cases "$rc" \
      --out "$OUT/window_attention_rows.json" > "$OUT/rows.log" 2>&1
    rows_summary
    e2e_backbones "${3:-100}"
    e2e_rows "${4:-70}" "${5:-70}"
    bc=infer1152x864/rdact_s3_D48/damsa1_shift,infer1152x864/rdact_s1_D8/damsa1_shift,infer1152x864/rdact_s1_D8/damsa2_shift,infer1152x864/rrt_s3_D32_E64_shift,infer1152x864/rrt_s1_D8_E8_shift
    BLOCK_VARIANT_CASES=$bc step "${6:-0}" python benchmarks/bench_blocks.py --variants --only "$bc" --budget-s $(( ${6:-0} * 4 / 5 )) \
      --variant-cases "$bc" --out "$OUT/blocks_rows.json" > "$OUT/blocks.log" 2>&1
    [ "${6:-0}" -gt 0 ] && grep -E "^(infer|per forward)|Error|rc=" "$OUT/blocks.log" | cut -c1-600 | tail -14
    # the CUDA correlation forwards (group, all_groups, all_groups_cl) at PatchmatchNet's stages 1 and 3
    step "${8:-45}" python benchmarks/bench_correlation.py --quick --compile none --skip triton \
      --cases pmn_stage1,pmn_stage3_D32 --bwd-modes "" --out "$OUT/correlation_fwd.json" > "$OUT/corr.log" 2>&1
    grep -E "^(pmn|cas)|FAILED|rc=|card" "$OUT/corr.log" | cut -c1-260 | tail -12
    # issue 5's GPU check of every paper shape with the default kernels, fp32 and bf16 (run 4 stopped after fp32)
    step "${7:-60}" python -m pytest -q -rf --tb=line -m gpu tests/test_window_attention_triton.py -k "paper_shapes and default" \
      > "$OUT/check_wa.log" 2>&1
    grep -E "passed|failed|FAILED|error|rc=" "$OUT/check_wa.log" | cut -c1-400 | tail -8
    # the CUDA correlation kernels (fifteenth session: 32-bit plane offsets) at every benchmark shape, fp32 + bf16
    step "${9:-60}" python -m pytest -q -rf --tb=line -m gpu tests/test_correlation_fused.py > "$OUT/check_corr.log" 2>&1
    grep -E "passed|failed|FAILED|error|rc=" "$OUT/check_corr.log" | cut -c1-400 | tail -8
    ;;
  rows-min)  # the least that says whether the row-wise kernels pay: their sweep at RDACT stage 3 and 20,000 windows
    # limits: bash gpu_session.sh rows-min [sweep] (default 100)
    step "${2:-100}" python benchmarks/bench_window_attention.py --sweep-only --sweep-rows-only \
      --sweep-cases infer1152x864/rdact_s3_D48/damsa1_shift,large/20000win_2x7x7_1x8,infer1152x864/rrt_s3_D32_E64_shift \
      --out "$OUT/window_attention_rows.json" > "$OUT/rows.log" 2>&1
    rows_summary
    ;;
  corr)  # the correlation benchmark and the measured auto table
    step "${2:-220}" python benchmarks/bench_correlation.py --quick --compile fp32 --out "$OUT/correlation.json" \
      --write-auto costformer/ops/auto_table.json > "$OUT/corr.log" 2>&1; cp costformer/ops/auto_table.json "$OUT/" 2>/dev/null
    grep -E "^(pmn|cas)|FAILED|rc=|card" "$OUT/corr.log" | cut -c1-230 | tail -40
    ;;
  last)  # the headline numbers only, for a call of about 4 minutes
    step "${2:-140}" python benchmarks/bench_window_attention.py --budget-s 70 --out "$OUT/window_attention.json" \
      --only infer1152x864/rdact_s1_D8/damsa1_shift,large/20000win_2x7x7_1x8,infer1152x864/rrt_s3_D32_E64_shift,large/20000win_2x7x7_2x32,infer1152x864/rdact_s3_D48/damsa1,train640x512b4/rdact_s1_D8/damsa1_shift \
      > "$OUT/bench.log" 2>&1
    step "${3:-70}" python benchmarks/bench_correlation.py --quick --compile none --cases pmn_stage3_D32,pmn_stage1,cas_stage1 \
      --out "$OUT/correlation.json" \
      --write-auto costformer/ops/auto_table.json >> "$OUT/bench.log" 2>&1; cp costformer/ops/auto_table.json "$OUT/" 2>/dev/null
    grep -E "^(infer|train|large|pmn|cas)|FAILED|rc=|card" "$OUT/bench.log" | cut -c1-260 | tail -40
    ;;
  e2e)
    step 420 python benchmarks/bench_e2e.py --bf16 --compile-layers --reps 15 --out "$OUT/e2e.json" > "$OUT/e2e.log" 2>&1
    tail -75 "$OUT/e2e.log"
    step 120 python benchmarks/bench_window_attention.py --sweep-only --out "$OUT/window_attention_sweep.json" > "$OUT/sweep.log" 2>&1
    grep -E "sweep|FAILED" "$OUT/sweep.log" | cut -c1-200 | tail -40
    ;;
  train)  # the shipped-weights command of the README, at the paper's training size, on this GPU
    step $(( ${2:-4} * 60 + 240 )) python benchmarks/compare_models.py --out runs/compare-gpu --steps 0 --time-budget "${2:-4}" \
      --seeds 0 1 --width 640 --height 512 --batch-size 4 --views 5 --train-scenes 48 --eval-scenes 6 --workers 2 \
      --export "$OUT/weights" --results "$OUT" > "$OUT/train.log" 2>&1
    grep -vE "^\s*$" "$OUT/train.log" | tail -30
    ;;
  *) echo "usage: $0 check|bench|all|run3|close|rows|short|mini|tiny|wa-debug|split|corr|last|e2e|train"; exit 2 ;;
esac
