#!/usr/bin/env bash
# The tuning behind the `cpu` preset (ppo.config.CPU_1M): 2 seeds, 1M env steps each, the preset
# against the candidates below (`--set` overrides of it), each in its own folder under
# results/tuning/. Resumable: rerun it and finished cells are read back.
# `python -m sweeps.tuning` tabulates what it wrote (results/tuning/tuning.md; README: The cpu preset).
set -euo pipefail
cd "$(dirname "$0")/.."
run() {  # run CANDIDATE GLOB [--set F=V ...]
  local name=$1 only=$2; shift 2
  python -m sweep table --seeds 2 --only "$only" --out "results/tuning/$name" --no-video --no-progress "$@"
}
run cpu 'Multi*__SA'                                   # the preset on every table task
run rewscale 'MultiAnt__SA' --set normalize_rewards=true  # the weakest task, with reward scaling
run cpu 'MultiHopper__3A-Sh-Decent-Comp'               # the preset in a 3-racer race
run gaussian 'MultiHalfCheetah__SA' --set distribution=gaussian  # is Beta holding HalfCheetah back?
# the paper's full-batch update at the old cpu shape (16 worlds x 256 steps), cut to 1M steps
run paper-shape 'MultiHopper__SA' --set rollout_length=256 --set num_minibatches=1 --set num_epochs=15 \
  --set learning_rate=5e-4 --set ent_coef=0.01
