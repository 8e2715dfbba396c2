#!/bin/bash
# Prepared in session 10 (2026-12-14), not yet run. For a session that gets one device call only: train SAC
# (train2.sh, ALGOS=sac) and run the refinement-weight ablation from its exported policy in the same call,
# at a target the policy reaches (default the LSA: the two SAC runs so far reached only it), deterministic and
# sampled. Same gpu_src/ + carry [.whl] as the others. E.g. BUDGET_sac=200 ATGT=lsa ATMO=270 bash gpu_src/train_ablate.sh
# (timeout_s 600: ~200 + 30 s training and export, the ablation (~230-280 s compile on the GPU in session 9), the sampled rows ~60 s).
set -u
ROOT=$PWD
ALGOS=sac bash gpu_src/train2.sh
export PYTHONPATH=/tmp/site:$PWD/gpu_src:$PWD/gpu_src/experiments PYTHONUNBUFFERED=1
export XLA_FLAGS=--xla_gpu_autotune_level=0
O=$OUT; R=/tmp/train_ablate_out; mkdir -p $R
P=$ROOT/runs/experiments/full/sac/policy; PT=
# PERT=1 (per-target policies, train2.sh): the ablation runs the policy trained on ATGT alone
[ "${PERT:-0}" = 1 ] && { P=$ROOT/runs/experiments/full/sac; PT=--per-target; }
cd gpu_src && ln -sfn $ROOT/.jax_cache .jax_cache
/usr/bin/time -v timeout ${ATMO:-280} python3 experiments/ablation_lambda.py --checkpoint $P $PT --target ${ATGT:-lsa} \
  --out $R/ablation_lambda > $R/ablation.log 2>&1
# The sampled rows run the same compiled program (from the cache) if time is left.
timeout ${STMO:-60} python3 experiments/ablation_lambda.py --checkpoint $P $PT --target ${ATGT:-lsa} --sampled \
  --out $R/ablation_lambda_sampled >> $R/ablation.log 2>&1
grep -v "^\s*$" $R/ablation.log | tail -25 | cut -c1-300
tar -czf $O/ablation.tgz -C $R .
