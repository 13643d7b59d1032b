#!/usr/bin/env bash
# GPU checks and benchmarks on a lent machine, one part per device call (each well under 10 minutes):
#   bash benchmarks/device_run.sh drop-in   # PatchmatchNet with the official weights: the GPU tests of the drop-in
#                                           # (fused build and CUDA graphs against the official TorchScript module),
#                                           # the CUDA-graph and model GPU tests, then bench_e2e of PatchmatchNet and
#                                           # CostFormer-PatchmatchNet beside the official module (fp32, bf16)
# The published PatchmatchNet files live beside the checkout (../shared/peers/patchmatchnet); the device copy
# has only the repository, so carry them: `cp -r ../shared/peers .carry/` here, `carry: [".carry"]` in the call.
# Logs and JSON land in $OUT (8 files come back at most).
set -u
part=${1:-drop-in}
OUT=${OUT:-device-out}
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT"
if [ ! -e ../shared/peers ] && [ -d .carry/peers ]; then mkdir -p ../shared && ln -s "$PWD/.carry/peers" ../shared/peers; fi
nvidia-smi --query-gpu=name,memory.used,memory.total,clocks.sm --format=csv,noheader
python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name(0))"
step() {  # step LIMIT CMD...: CMD under a time limit of LIMIT seconds
  local limit=$1; shift
  echo "=== $* (limit ${limit}s)"; local t0=$SECONDS; timeout "$limit" "$@"; echo "=== rc=$? in $((SECONDS - t0))s"; }
card=$(python -c "import torch; print(torch.cuda.get_device_name(0).replace(' ', '_'))")
case "$part" in
  drop-in)
    step 240 python -m pytest -q -rf --tb=short -m gpu tests/test_official_patchmatchnet.py tests/test_graphed.py \
      > "$OUT/tests_drop_in.log" 2>&1; tail -5 "$OUT/tests_drop_in.log"
    step 330 python benchmarks/bench_e2e.py --models patchmatchnet,costformer-patchmatchnet --train-models "" --bf16 \
      --variants eager,fused+fold,fused+fold/bf16 --reps 10 --out "$OUT/e2e_drop_in_$card.json" 2>&1 \
      | tee "$OUT/e2e_drop_in.log" | tail -45
    ;;
  *) echo "unknown part $part"; exit 2 ;;
esac
