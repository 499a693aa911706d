#!/usr/bin/env bash
# The tuning behind the `cpu` preset (ppo.config.CPU_1M): 2 seeds, 1M env steps each, the preset
# against the candidates below (`--set` overrides of it), each in its own folder under
# results/tuning/. Resumable: rerun it and finished cells are read back.
# `python -m sweeps.tuning` tabulates what it wrote (results/tuning/tuning.md; docs/cpu_preset.md).
set -euo pipefail
cd "$(dirname "$0")/.."
run() {  # run CANDIDATE GLOB [--set F=V ...]
  local name=$1 only=$2; shift 2
  # the tuning ran under Gymnasium's exact physics, the c default of its time
  python -m sweep table --seeds 2 --only "$only" --out "results/tuning/$name" --gymnasium-physics \
    --no-video --no-progress "$@"
}
run cpu 'Multi[!A]*__SA'                               # the preset on every table task but Ant
# Ant's cells ran before Ant's own initial log std (ppo.config.CPU_1M_TASK_FIELDS): CPU_1M's 0.0
run cpu 'MultiAnt__SA' --set init_log_std=0.0
run rewscale 'MultiAnt__SA' --set init_log_std=0.0 --set normalize_rewards=true  # the weakest task, with reward scaling
run cpu 'MultiHopper__3A-Sh-Decent-Comp'               # the preset in a 3-racer race
run gaussian 'MultiHalfCheetah__SA' --set distribution=gaussian  # is Beta holding HalfCheetah back?
# the paper's full-batch update at the old cpu shape (16 worlds x 256 steps), cut to 1M steps
run paper-shape 'MultiHopper__SA' --set rollout_length=256 --set num_minibatches=1 --set num_epochs=15 \
  --set learning_rate=5e-4 --set ent_coef=0.01
# Ant, the one task below published PPO at 2 seeds: less exploration noise at the start (Tianshou's
# initial log std; Ant's control cost 0.5 makes std-1 noise cost more than the healthy reward), and
# the published settings' discount
run logstd 'MultiAnt__SA' --set init_log_std=-0.5  # now Ant's preset
# gamma 0.99 ('MultiAnt__SA' --set gamma=0.99) was stopped at update 180 of 500: eval 20 and 25 at
# update 80, 70 and 39 at 140 (the preset: 116 and 10, 185 and 20; logstd: 944 and 678, 1208 and 1014)
