#!/usr/bin/env bash
# GPU checks and benchmarks on a lent machine, one part per device call (each well under 10 minutes);
# each part is named by what it measures:
#   bash benchmarks/device_run.sh drop-in   # PatchmatchNet with the official weights: the GPU tests of the drop-in
#                                           # (fused build and CUDA graphs against the official TorchScript module,
#                                           # CUDA-graph inference), then bench_e2e of PatchmatchNet and
#                                           # CostFormer-PatchmatchNet beside the official module (fp32, bf16)
#   bash benchmarks/device_run.sh drop-in-short  # the same within 5 minutes: the fused build against the official
#                                           # module at 324x244, PatchmatchNet's e2e beside the official module (fp32),
#                                           # and our builds against the module beside its own spread (official_spread)
#   bash benchmarks/device_run.sh memory    # inference memory and time against image size beside the official module
#                                           # (bench_memory, its picture), and what is alive at the peak at 1920x1056
#   bash benchmarks/device_run.sh train-piece ARGS...  # one piece of a GPU training run (costformer train ARGS,
#                                           # e.g. --model costformer-patchmatchnet --init costformer/weights/patchmatchnet.pt
#                                           # --width 640 --height 512 --batch-size 4 --views 5 --steps 20000 --bf16):
#                                           # continues .carry/train-run for at most 480 s (--resume --time-limit), says how
#                                           # far the run is; last.pt, metrics.jsonl and tensorboard.tar come back in $OUT
#                                           # (put them into .carry/train-run before the next piece's call)
#   bash benchmarks/device_run.sh experiment ARGS...  # one piece of benchmarks/compare_models.py ARGS (give --time-limit:
#                                           # the seconds until the runs stop, rendering included, well under the 570 s here,
#                                           # e.g. --models patchmatchnet costformer-patchmatchnet --seeds 0 1 --init
#                                           # costformer/weights/patchmatchnet.pt --baselines official-patchmatchnet=costformer/
#                                           # weights/patchmatchnet.pt --width 640 --height 512 --views 5 --steps 4000
#                                           # --augment --time-limit 420): continues the runs in
#                                           # .carry/experiment; each run comes back as <run>.tar in $OUT (put them into
#                                           # .carry/experiment before the next piece's call), and the results JSON once
#                                           # every run is done
#   bash benchmarks/device_run.sh tests     # the GPU tests (pytest -m gpu) but the window attention's, in three processes
#                                           # at once (the training steps' with the norms')
#   bash benchmarks/device_run.sh tests-attention  # the window attention's GPU tests, fp32 and bf16 paper shapes in two
#                                           # processes (each family on every paper shape: ~8 minutes on an H200)
#   bash benchmarks/device_run.sh tests-training   # the training step's GPU tests alone (loss curves, resume)
#   bash benchmarks/device_run.sh sanitize  # the window kernels' token arithmetic at RDACT's training launches
#                                           # (tests/test_window_tokens.py), the row-wise attention backward there against
#                                           # the reference, 20 repeats a launch (sanitize_window_attention.py --compare), then under
#                                           # compute-sanitizer's memory checker (benchmarks/sanitize_window_attention.py)
#   bash benchmarks/device_run.sh train-step-graphed  # the fused training ops' GPU tests, bench_e2e's training rows of
#                                           # all six models (op by op, graphed fp32 and bf16), then CostFormer-PatchmatchNet's
#                                           # graphed fp32 profile
#   bash benchmarks/device_run.sh e2e       # bench_e2e: all six models' inference (fp32, bf16, graphs) and the
#                                           # training step of PatchmatchNet and CostFormer-PatchmatchNet
#   bash benchmarks/device_run.sh kernels   # the window-attention, correlation, pyramid-merge and folded conv block
#                                           # benchmarks (peers, floors, errors)
#   bash benchmarks/device_run.sh bf16-account  # fp32 against bf16 part by part (bf16_account.py): PatchmatchNet's and
#                                           # CostFormer-PatchmatchNet's inference, then each one's training step
#   bash benchmarks/device_run.sh bf16-account-cascades  # the same for the cascades' inference (CasMVSNet, UniMVSNet,
#                                           # with and without the plug-ins)
#   bash benchmarks/device_run.sh unimvsnet-cost [DIR]  # UniMVSNet's fused adaptive cost: its GPU tests, bench_correlation's
#                                           # uni_* cases, then bench_e2e of UniMVSNet and CostFormer-UniMVSNet (fused, bf16,
#                                           # graphed); with DIR (another tree, e.g. `git archive REV costformer kernels
#                                           # benchmarks csrc | tar -x -C .carry/ab/old`, carried) the two trees take turns
#   bash benchmarks/device_run.sh e2e-inference  # bench_e2e: all six models' inference (eager, fused, bf16, graphs)
#                                           # beside the official module, no training rows
#   bash benchmarks/device_run.sh train-step  # the training step: bench_e2e's training rows of PatchmatchNet and
#                                           # CostFormer-PatchmatchNet (fused, fused+graph, fp32 and bf16; why a capture
#                                           # failed, if one did), then both graphed bf16 steps' profiles
#   bash benchmarks/device_run.sh norms     # the training step's per-layer ops: their GPU tests, then bench_norms of the
#                                           # BatchNorm + ReLU, the LayerNorm and the pointwise nets' 1x1x1 convs against
#                                           # cuDNN / ATen and torch.compile, and the BatchNorm on channels-last maps
#   bash benchmarks/device_run.sh train-cascades [MODELS]  # bench_e2e's training rows of the cascade models
#                                           # (default casmvsnet,costformer-casmvsnet,unimvsnet,costformer-unimvsnet),
#                                           # each at its backbone's own batch and views at 640x512 (fused, fused+graph,
#                                           # fused+graph/bf16); each model's rows are kept as it finishes
#   bash benchmarks/device_run.sh ab-csrc DIR [ARGS...]  # this checkout's CUDA extension against the csrc tree DIR
#                                           # (e.g. `git archive REV csrc | tar -x -C .carry/before`, carried): the
#                                           # correlation kernels' time in a training step and the graphed steps, each
#                                           # extension in turn (benchmarks/ab_csrc.py ARGS, e.g. --batch FILE)
#   bash benchmarks/device_run.sh ab-inference DIR  # the host path and PatchmatchNet's / CostFormer-PatchmatchNet's
#                                           # inference (op by op and graphed, fp32 and bf16) of this checkout against
#                                           # the tree DIR (e.g. `git archive REV costformer kernels benchmarks csrc | tar
#                                           # -x -C .carry/ab/old`, carried), taking turns, after the GPU tests of the
#                                           # fused blocks and launches; each tree its own PYTHONPATH and extension build;
#                                           # the JSONs come back in one ab_inference_<card>.tar
#   bash benchmarks/device_run.sh ab-train DIR  # CostFormer-PatchmatchNet's graphed training step (fp32, bf16) of this
#                                           # checkout against the tree DIR (as ab-inference's), taking turns, after the
#                                           # GPU tests of the fused transformer ops; PatchmatchNet's step once beside them;
#                                           # the JSONs come back in one ab_train_<card>.tar
#   bash benchmarks/device_run.sh profile   # host time against GPU time, launches and top kernels of PatchmatchNet and
#                                           # CostFormer-PatchmatchNet: inference (1152x864) and training step (640x512,
#                                           # batch 4), fp32 and bf16, all in one file
# Triton's compiled kernels can travel between calls, which saves the cold compile (PatchmatchNet's graphed training
# fp32 row did not finish in 130 s cold on an H200; its bf16 row, with the cache, took a 26 s call): with .carry/triton-cache/cache.tgz.* here (carry
# ".carry/triton-cache"), the cache is unpacked before the part runs; with PACK_TRITON_CACHE=1 it is packed again into
# $OUT/cache.tgz.* (pieces of 15 MiB, two of the 8 files that come back) to be put into .carry/triton-cache.
# The published PatchmatchNet files live beside the checkout (../shared/peers/patchmatchnet); the device copy
# has only the repository, so carry them: `cp -r ../shared/peers .carry/` here, `carry: [".carry"]` in the call.
# Logs and JSON land in $OUT (8 files come back at most); copy the JSON into benchmarks/results/.
set -u
part=${1:-drop-in}
OUT=${OUT:-device-out}
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT"
if [ ! -e ../shared/peers ] && [ -d .carry/peers ]; then mkdir -p ../shared && ln -s "$PWD/.carry/peers" ../shared/peers; fi
export TRITON_CACHE_DIR=${TRITON_CACHE_DIR:-/tmp/triton-cache}
if ls .carry/triton-cache/cache.tgz.* > /dev/null 2>&1; then
  mkdir -p "$TRITON_CACHE_DIR" && cat .carry/triton-cache/cache.tgz.* | tar -xz -C "$TRITON_CACHE_DIR"
fi
pack_cache() { [ "${PACK_TRITON_CACHE:-0}" = 1 ] && tar -czf - -C "$TRITON_CACHE_DIR" . | split -b 15m - "$OUT/cache.tgz."; }
trap pack_cache EXIT
nvidia-smi --query-gpu=name,memory.used,memory.total,clocks.sm --format=csv,noheader
python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name(0))"
step() {  # step LIMIT CMD...: CMD under a time limit of LIMIT seconds
  local limit=$1; shift
  echo "=== $* (limit ${limit}s)"; local t0=$SECONDS; timeout "$limit" "$@"; echo "=== rc=$? in $((SECONDS - t0))s"; }
capture_errors() {  # capture_errors JSON: why a training row's CUDA-graph capture failed, where one did
  python -c "import json,sys; [print(r['model'], v, x['capture_error'][:2500]) for r in json.load(open(sys.argv[1]))['train_step'] for v, x in r['variants'].items() if 'capture_error' in x]" "$1" 2>/dev/null; }
card=$(python -c "import torch; print(torch.cuda.get_device_name(0).replace(' ', '_'))")
case "$part" in
  drop-in)
    step 200 python -m pytest -q -rf --tb=short -m gpu tests/test_official_patchmatchnet.py tests/test_graphed.py \
      > "$OUT/tests_drop_in.log" 2>&1; tail -5 "$OUT/tests_drop_in.log"
    step 240 python benchmarks/bench_e2e.py --models patchmatchnet,costformer-patchmatchnet --train-models "" --bf16 \
      --variants eager,fused+fold,fused+fold/bf16 --reps 10 --out "$OUT/e2e_drop_in_$card.json" 2>&1 \
      | tee "$OUT/e2e_drop_in.log" | tail -45
    ;;
  drop-in-short)
    step 130 python -m pytest -q -rf --tb=short -m gpu tests/test_official_patchmatchnet.py -k "fused_build and 324" \
      > "$OUT/tests_drop_in.log" 2>&1; tail -5 "$OUT/tests_drop_in.log"
    step 100 python benchmarks/bench_e2e.py --models patchmatchnet --train-models "" --variants fused+fold --reps 5 \
      --out "$OUT/e2e_drop_in_$card.json" 2>&1 | tee "$OUT/e2e_drop_in.log" | tail -20
    step 60 python benchmarks/official_spread.py --out "$OUT/official_spread_$card.json" 2>&1 | grep -v -i warn
    ;;
  memory)
    step 220 python benchmarks/bench_memory.py --out "$OUT/memory_$card.json" --png "$OUT/memory_$card.png" 2>&1 \
      | tee "$OUT/memory.log" | tail -50
    for model in official patchmatchnet costformer-patchmatchnet; do
      which="--model $model"; [ "$model" = official ] && which="--official ../shared/peers/patchmatchnet/module_000007.pt"
      step 40 python benchmarks/memory_account.py $which --height 1056 --width 1920 --rows 30 >> "$OUT/accounts.txt" 2>&1
    done
    grep -A3 "^peak above" "$OUT/accounts.txt"
    ;;
  train-piece)
    shift
    run_dir=.carry/train-run
    mkdir -p "$run_dir"
    [ -f "$run_dir/tensorboard.tar" ] && tar -xf "$run_dir/tensorboard.tar" -C "$run_dir" && rm "$run_dir/tensorboard.tar"
    step 540 python -m costformer train --out "$run_dir" --resume --time-limit 480 --no-progress "$@" 2>&1 \
      | tee "$OUT/train_piece.log" | tail -20
    cp "$run_dir/last.pt" "$run_dir/metrics.jsonl" "$OUT/" 2>/dev/null
    [ -d "$run_dir/tensorboard" ] && tar -cf "$OUT/tensorboard.tar" -C "$run_dir" tensorboard
    python -c "import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; print('the run is at step', r[-1]['step'])" \
      "$run_dir/metrics.jsonl" 2>/dev/null || echo "no step logged yet"
    ;;
  experiment)
    shift
    run_dir=.carry/experiment
    mkdir -p "$run_dir"
    for t in "$run_dir"/*.tar; do [ -f "$t" ] && tar -xf "$t" -C "$run_dir" && rm "$t"; done
    step 570 python benchmarks/compare_models.py --out "$run_dir" --results "$OUT" "$@" 2>&1 \
      | tee "$OUT/experiment.log" | grep -v -i warn | tail -40
    for d in "$run_dir"/*_seed*/; do
      [ -d "$d" ] || continue; name=$(basename "$d")
      tar -cf "$OUT/$name.tar" -C "$run_dir" "$name" $( [ -f "$run_dir/$name.log" ] && echo "$name.log" )
      python -c "import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; print(sys.argv[2], 'at step', r[-1]['step'])" \
        "$d/metrics.jsonl" "$name" 2>/dev/null
    done
    ;;
  tests-attention)
    ( step 560 python -m pytest -q -rf --tb=short -m gpu tests/test_window_attention_triton.py \
      -k "not paper_shapes and not reads_only or fp32" \
      > "$OUT/tests_attention_fp32.log" 2>&1 ) &
    ( step 560 python -m pytest -q -rf --tb=short -m gpu tests/test_window_attention_triton.py -k "paper_shapes and bf16" \
      > "$OUT/tests_attention_bf16.log" 2>&1 ) &
    wait
    grep -hE "passed|failed|error|rc=" "$OUT"/tests_attention_*.log
    ;;
  sanitize)
    step 120 python -m pytest -q -rf --tb=short -m gpu tests/test_window_tokens.py > "$OUT/tests_window_tokens.log" 2>&1
    grep -hE "passed|failed|outside|missing|rc=" "$OUT/tests_window_tokens.log" | tail -12
    step 150 python benchmarks/sanitize_window_attention.py --compare 20 > "$OUT/compare_window_attention.log" 2>&1
    python -c "import re,sys; [print(l.rstrip()) for l in open(sys.argv[1]) if not l.startswith('ok') or 'False' in l or max(map(float, re.findall(r'd\w+ ([0-9.e+-]+)', l)) or [0]) > 0.05]" \
      "$OUT/compare_window_attention.log" | head -24; grep -c "^ok" "$OUT/compare_window_attention.log"
    PYTORCH_NO_CUDA_MEMORY_CACHING=1 step 400 compute-sanitizer --tool memcheck --error-exitcode 3 --print-limit 10 \
      python benchmarks/sanitize_window_attention.py > "$OUT/sanitize_window_attention.log" 2>&1
    grep -vE "Host Frame|^ok" "$OUT/sanitize_window_attention.log" | head -40; grep -c "^ok" "$OUT/sanitize_window_attention.log"
    ;;
  tests-training)
    step 560 python -m pytest -q -rf --tb=short -s -m gpu tests/test_training_step.py > "$OUT/tests_training.log" 2>&1
    grep -hE "steps|resumed|passed|failed|error|rc=" "$OUT/tests_training.log"
    ;;
  train-step-graphed)
    step 120 python -m pytest -q -rf --tb=short -m gpu tests/test_transformer_block.py tests/test_pointwise_net.py \
      -k "fused_backward or trains_through or training_mode" > "$OUT/tests_training_ops.log" 2>&1
    grep -hE "passed|failed|Error" "$OUT/tests_training_ops.log" | tail -5
    step 360 python benchmarks/bench_e2e.py --models "" --official "" --bf16 --train-variants fused,fused+graph,fused+graph/bf16 \
      --train-models patchmatchnet,costformer-patchmatchnet,casmvsnet,costformer-casmvsnet,unimvsnet,costformer-unimvsnet \
      --train-reps 5 --out "$OUT/e2e_train_$card.json" 2>&1 | tee "$OUT/e2e_train.log" | grep -E "train|ratio|over|speedup" | tail -40
    capture_errors "$OUT/e2e_train_$card.json"
    step 80 python benchmarks/profile_model.py --model costformer-patchmatchnet --train --graphs --rows 30 \
      --out "$OUT/profile_train_graphed_$card.txt" > /dev/null 2>&1; head -3 "$OUT/profile_train_graphed_$card.txt"
    ;;
  tests)
    ( step 500 python -m pytest -q -rf --tb=short -m gpu tests/test_transformer_block.py tests/test_correlation_fused.py \
      tests/test_view_adaptive_cost.py > "$OUT/tests_blocks_correlation.log" 2>&1 ) &
    ( step 500 python -m pytest -q -rf --tb=short -m gpu tests/test_cascade_models.py tests/test_official_patchmatchnet.py \
      tests/test_graphed.py tests/test_channels_last.py tests/test_conv_relu.py > "$OUT/tests_models.log" 2>&1 ) &
    ( step 500 python -m pytest -q -rf --tb=short -s -m gpu tests/test_training_step.py tests/test_batch_norm.py \
      tests/test_layer_norm.py \
      > "$OUT/tests_training.log" 2>&1 ) &
    wait
    grep -hE "passed|failed|error|rc=" "$OUT"/tests_*.log
    ;;
  e2e)
    step 560 python benchmarks/bench_e2e.py --bf16 --reps 10 --train-reps 5 --out "$OUT/e2e_$card.json" 2>&1 \
      | tee "$OUT/e2e.log" | tail -60
    ;;
  kernels)
    step 300 python benchmarks/bench_window_attention.py --quick --budget-s 200 --out "$OUT/window_attention_$card.json" 2>&1 \
      | tail -40
    step 220 python benchmarks/bench_correlation.py --quick --compile fp32 --out "$OUT/correlation_$card.json" 2>&1 | tail -30
    step 100 python benchmarks/bench_pyramid_merge.py --compile --out "$OUT/pyramid_merge_$card.json" 2>&1 | tail -8
    step 150 python benchmarks/bench_conv_relu.py --compile --out "$OUT/conv_relu_$card.json" 2>&1 | grep -v -i warn | tail -8
    ;;
  bf16-account)
    step 90 python benchmarks/bf16_account.py --model patchmatchnet,costformer-patchmatchnet --rows 25 \
      --json "$OUT/bf16_account_inference_$card.json" 2>&1 | grep -v USDT | tee "$OUT/bf16_account.log" | head -70
    for model in patchmatchnet costformer-patchmatchnet; do
      step 150 python benchmarks/bf16_account.py --train --model $model --rows 25 \
        --json "$OUT/bf16_account_train_${model}_$card.json" 2>&1 | grep -v USDT | tee "$OUT/bf16_account_train_$model.log" \
        | head -36
    done
    ;;
  bf16-account-cascades)
    step 300 python benchmarks/bf16_account.py --model casmvsnet,costformer-casmvsnet,unimvsnet,costformer-unimvsnet \
      --rows 25 --json "$OUT/bf16_account_inference_cascades_$card.json" 2>&1 | grep -v USDT \
      | tee "$OUT/bf16_account_cascades.log" | head -120
    ;;
  unimvsnet-cost)
    step 150 python -m pytest -q -rf --tb=short -m gpu tests/test_view_adaptive_cost.py 2>&1 | tail -3
    step 200 python benchmarks/bench_correlation.py --quick --compile fp32 --cases uni_stage1,uni_stage2,uni_stage3 \
      --out "$OUT/correlation_adaptive_$card.json" 2>&1 | tail -12
    other=${2:+$(cd "$2" && pwd)}
    for tree in this ${other:+other this other}; do
      if [ $tree = this ]; then root=$PWD; else root=$other; fi
      COSTFORMER_BUILD_DIR=/tmp/ext-$tree PYTHONPATH="$root" step 120 python "$root/benchmarks/bench_e2e.py" \
        --models unimvsnet,costformer-unimvsnet --train-models "" --official "" --bf16 \
        --variants fused+fold,fused+fold/bf16 --reps 10 --out "$OUT/e2e_unimvsnet_${tree}_$SECONDS.json" 2>&1 \
        | grep -E "^  (unimvsnet|costformer)|===|Error"
    done
    ;;
  e2e-inference)
    step 400 python benchmarks/bench_e2e.py --bf16 --train-models "" --variants eager,fused+fold,fused+fold/bf16 \
      --reps 10 --out "$OUT/e2e_inference_$card.json" 2>&1 | tee "$OUT/e2e_inference.log" | tail -45
    ;;
  train-step)
    step 330 python benchmarks/bench_e2e.py --models "" --official "" --train-models patchmatchnet,costformer-patchmatchnet \
      --bf16 --train-variants fused,fused+graph,fused/bf16,fused+graph/bf16 --train-reps 5 \
      --out "$OUT/e2e_train_$card.json" 2>&1 | tee "$OUT/e2e_train.log" | grep -E "train|ratio|over|speedup" | tail -16
    capture_errors "$OUT/e2e_train_$card.json"
    for model in patchmatchnet costformer-patchmatchnet; do
      step 70 python benchmarks/profile_model.py --model $model --train --graphs --bf16 --rows 25 --out "$OUT/profile.part" \
        > /dev/null 2>&1; cat "$OUT/profile.part" >> "$OUT/profile_train_graphed_bf16_$card.txt"; rm -f "$OUT/profile.part"
    done
    head -3 "$OUT/profile_train_graphed_bf16_$card.txt"
    ;;
  norms)
    step 80 python -m pytest -q -rf --tb=short -m gpu tests/test_batch_norm.py tests/test_layer_norm.py \
      tests/test_pointwise_conv.py > "$OUT/test_norms.log" 2>&1; grep -E "passed|failed|Error" "$OUT/test_norms.log" | tail -5
    for op in batch_norm layer_norm pointwise_conv; do
      step 110 python benchmarks/bench_norms.py --op $op --compile 1 --out "$OUT/${op}_$card.json" 2>&1 \
        | tee "$OUT/$op.log" | grep -v -i warn | tail -14
    done
    step 110 python benchmarks/bench_norms.py --op batch_norm --channels-last --compile 1 \
      --out "$OUT/batch_norm_channels_last_$card.json" 2>&1 | tee "$OUT/batch_norm_channels_last.log" | grep -v -i warn | tail -14
    ;;
  train-cascades)
    models=${2:-casmvsnet,costformer-casmvsnet,unimvsnet,costformer-unimvsnet}
    step 560 python benchmarks/bench_e2e.py --models "" --official "" --bf16 --train-reps 5 --train-models "$models" \
      --train-variants fused,fused+graph,fused+graph/bf16 \
      --out "$OUT/e2e_train_cascades_$card.json" 2>&1 | tee "$OUT/e2e_train_cascades.log" \
      | grep -E "train|ratio|over|speedup" | tail -30
    capture_errors "$OUT/e2e_train_cascades_$card.json"
    ;;
  ab-csrc)
    shift
    before=${1:?ab-csrc needs the other csrc tree}; shift
    step 560 python benchmarks/ab_csrc.py --before "$before" --out "$OUT/ab_csrc_$card.json" "$@" 2>&1 \
      | tee "$OUT/ab_csrc.log" | grep -E "kernels|train|wrote|rror" | tail -40
    ;;
  ab-inference)
    other=$(cd "${2:?ab-inference needs the other tree}" && pwd)
    export COSTFORMER_BUILD_DIR=/tmp/ext-this
    ( step 300 python -m pytest -q -rf --tb=short -m gpu tests/test_launch.py > "$OUT/tests_ab_1.log" 2>&1 ) &
    ( step 300 python -m pytest -q -rf --tb=short -m gpu tests/test_transformer_block.py > "$OUT/tests_ab_2.log" 2>&1 ) &
    ( step 300 python -m pytest -q -rf --tb=short -m gpu tests/test_prepared.py tests/test_graphed.py \
      > "$OUT/tests_ab_3.log" 2>&1 ) &
    wait; cat "$OUT"/tests_ab_?.log > "$OUT/tests_ab.log"; rm "$OUT"/tests_ab_?.log; grep -E "passed|failed|rc=" "$OUT/tests_ab.log"
    ( cd "$other" && COSTFORMER_BUILD_DIR=/tmp/ext-other PYTHONPATH="$other" python -c \
      "from costformer.ops.correlation import cuda_extension; print('other tree extension:', cuda_extension() is not None)" )
    mkdir -p "$OUT/ab"
    for tree in this other this other; do
      if [ $tree = this ]; then root=$PWD; else root=$other; fi
      COSTFORMER_BUILD_DIR=/tmp/ext-$tree PYTHONPATH="$root" step 60 python "$root/benchmarks/host_path.py" --device cuda \
        --size 1152x864 --batches 5 --json "$OUT/ab/host_path_${tree}_$SECONDS.json" 2>&1 | grep -E "layer|RRT|forward|share|===|Error"
      COSTFORMER_BUILD_DIR=/tmp/ext-$tree PYTHONPATH="$root" step 90 python "$root/benchmarks/bench_e2e.py" \
        --models patchmatchnet,costformer-patchmatchnet --train-models "" --official "" --bf16 \
        --variants fused+fold,fused+fold/bf16 --reps 10 --out "$OUT/ab/e2e_${tree}_$SECONDS.json" 2>&1 \
        | grep -E "^  (patchmatchnet|costformer)|===|Error"
    done
    tar -cf "$OUT/ab_inference_$card.tar" -C "$OUT" ab && rm -r "$OUT/ab"  # one file: at most 8 come back
    ;;
  ab-train)
    other=$(cd "${2:?ab-train needs the other tree}" && pwd)
    export COSTFORMER_BUILD_DIR=/tmp/ext-this
    ( step 240 python -m pytest -q -rf --tb=short -m gpu tests/test_transformer_block.py > "$OUT/tests_ab_1.log" 2>&1 ) &
    ( step 240 python -m pytest -q -rf --tb=short -m gpu tests/test_pyramid_merge.py tests/test_prepared.py \
      > "$OUT/tests_ab_2.log" 2>&1 ) &
    wait; cat "$OUT"/tests_ab_?.log > "$OUT/tests_ab.log"; rm "$OUT"/tests_ab_?.log; grep -E "passed|failed|rc=" "$OUT/tests_ab.log"
    mkdir -p "$OUT/ab"
    COSTFORMER_BUILD_DIR=/tmp/ext-this step 120 python benchmarks/bench_e2e.py --models "" --official "" --bf16 \
      --train-models patchmatchnet --train-variants fused+graph,fused+graph/bf16 --train-reps 5 \
      --out "$OUT/ab/e2e_train_backbone_$SECONDS.json" 2>&1 | grep -E "^  patchmatchnet|===|Error"
    for tree in other this other this; do
      if [ $tree = this ]; then root=$PWD; else root=$other; fi
      COSTFORMER_BUILD_DIR=/tmp/ext-$tree PYTHONPATH="$root" step 100 python "$root/benchmarks/bench_e2e.py" \
        --models "" --official "" --bf16 --train-models costformer-patchmatchnet \
        --train-variants fused+graph,fused+graph/bf16 --train-reps 5 --out "$OUT/ab/e2e_train_${tree}_$SECONDS.json" 2>&1 \
        | grep -E "^  costformer|===|Error"
    done
    tar -cf "$OUT/ab_train_$card.tar" -C "$OUT" ab && rm -r "$OUT/ab"  # one file: at most 8 come back
    ;;
  profile)
    for model in patchmatchnet costformer-patchmatchnet; do
      for mode in "" --train; do
        for dtype in "" --bf16; do
          step 90 python benchmarks/profile_model.py --model $model $mode $dtype --rows 25 --out "$OUT/profile.part" \
            > /dev/null 2>"$OUT/profile.err"; tail -3 "$OUT/profile.err"
          [ -f "$OUT/profile.part" ] && { cat "$OUT/profile.part"; echo; } >> "$OUT/profile_$card.txt" \
            && head -3 "$OUT/profile.part" | grep -v '^$'; rm -f "$OUT/profile.part" "$OUT/profile.err"
        done
      done
    done
    ;;
  *) echo "unknown part $part (drop-in, drop-in-short, memory, train-piece, experiment, train-step, train-step-graphed, norms, train-cascades, tests, tests-attention, tests-training, e2e, e2e-inference, kernels, bf16-account, bf16-account-cascades, unimvsnet-cost, ab-csrc, ab-inference, ab-train, profile)"; exit 2 ;;
esac
