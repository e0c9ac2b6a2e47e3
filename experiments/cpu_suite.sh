#!/usr/bin/env bash
# The experiment tables of experiments/README.md at the small CPU budget they were measured with:
# models of hidden/dense 128 trained for a fixed number of optimizer steps each (steps, not minutes, so the
# budget does not depend on machine load; A and experiment 6: 800, fine-tuning 150, ensemble 400), evaluated on 60 val and
# 60 test clips spread over each split, MC M=20.
# Studies that need only a trained model (table 3, window grid, uncertainty) use the shipped paper6.
#
#   bash experiments/cpu_suite.sh A   # table 1, then table 4 and experiment 7 (reusing table 1's models)
#   bash experiments/cpu_suite.sh B   # experiment 6 (domain shift: run without and with motion augmentation, walk), 8 (ensemble)
#   bash experiments/cpu_suite.sh C   # table 3, window grid, uncertainty on the shipped paper6
#   bash experiments/cpu_suite.sh D   # float32 vs bfloat16 training (issue 8), seeds 0 and 1
# A and B can run at the same time. Results: runs/exp/*/table.md and results.json.
set -euo pipefail
BANK=${BANK:-runs/bank-ds2}
EXP=${EXP:-runs/exp}
SMALL=(--bank "$BANK" --models-dir "$EXP/models" --max-clips 60 --mc 20
       --set model.hidden=128 --set model.dense=128)
case "${1:?usage: cpu_suite.sh A|B|C|D}" in
  A)
    SMALL+=(--budget 800steps)
    python experiments/table1.py "${SMALL[@]}" --workdir "$EXP/table1"
    python experiments/table4_magnetic.py "${SMALL[@]}" --workdir "$EXP/table4"
    python experiments/accel_robustness.py "${SMALL[@]}" --workdir "$EXP/accel"
    ;;
  B)
    python experiments/domain_shift.py "${SMALL[@]}" --budget 800steps --workdir "$EXP/domain800" --content run \
      --finetune-budget 150steps
    python experiments/domain_shift.py "${SMALL[@]}" --budget 800steps --workdir "$EXP/domain800-aug" --content run \
      --finetune-budget 150steps --set data.augment.mirror_prob=0.5 --set data.augment.heading=true \
      --set data.augment.time_warp=0.2 --calibration-holdouts wave,walk
    python experiments/domain_shift.py "${SMALL[@]}" --budget 800steps --workdir "$EXP/domain800-aug-walk" --content walk \
      --finetune-budget 150steps --set data.augment.mirror_prob=0.5 --set data.augment.heading=true \
      --set data.augment.time_warp=0.2
    # the shipped width (hidden 256, dense 512; later --set overrides win), with cross-content calibration
    # of the novelty exponent (two more models: without run and wave-*, without run and walk*)
    python experiments/domain_shift.py "${SMALL[@]}" --budget 800steps --workdir "$EXP/domain800-aug-h256" --content run \
      --finetune-budget 150steps --set data.augment.mirror_prob=0.5 --set data.augment.heading=true \
      --set data.augment.time_warp=0.2 --set model.hidden=256 --set model.dense=512 --calibration-holdouts wave,walk
    # 6x: the cross-content exponent stored with the shipped pitchroll3 (models trained on all but one family)
    python experiments/cross_content.py "${SMALL[@]}" --budget 800steps --workdir "$EXP/cross-pitchroll3" --config pitchroll3 \
      --families wave,walk --set model.hidden=256 --set model.dense=512 --set data.augment.mirror_prob=0.5 \
      --set data.augment.heading=true --set data.augment.time_warp=0.2
    python experiments/ensemble.py "${SMALL[@]}" --budget 400steps --workdir "$EXP/ensemble" --content run --k 5 \
      --member-set model.hidden=64 --member-set model.dense=64
    ;;
  C)
    python experiments/table3_fps.py --bank "$BANK" --workdir "$EXP/table3" --checkpoint paper6 --max-clips 100
    python experiments/window_grid.py --bank "$BANK" --workdir "$EXP/window" --checkpoint paper6 --max-clips 20 \
      --mc 4 --past 10,30,130 --future 0,10,30
    python experiments/uncertainty.py --bank "$BANK" --workdir "$EXP/uncertainty" --checkpoint paper6 --max-clips 100
    ;;
  D)
    SMALL+=(--budget 800steps)
    for seed in 0 1; do
      python experiments/bf16_accuracy.py "${SMALL[@]}" --workdir "$EXP/bf16$([ $seed = 0 ] || echo -seed$seed)" --seed $seed
    done
    ;;
  *) echo "usage: cpu_suite.sh A|B|C|D" >&2; exit 2 ;;
esac
