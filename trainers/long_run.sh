#!/usr/bin/env bash
# The full preset's long run (docs/results/full/README.md), resumable on any machine.
#
#   setsid nohup bash trainers/long_run.sh >> ../long_run.log 2>&1 < /dev/null &
#
# Each step runs from a git worktree pinned beside this checkout (edits here never change
# code under a running stage), restores what this checkout's ledger and pretrained/full/
# hold, resumes what the root holds unfinished and runs the rest; a step that is done costs
# its restore only. Every process runs at the lowest priority, its session's group too.
#   ROOT     the stages' shared root (default: ../runs-full beside this checkout)
#   FROM     the first step to run (default: the first; the steps are named below)
#   STOP_BY  a duration from now (2h50m) or a time (ISO 8601, UTC unless it names a zone):
#            no step starts after it, and the run-rest and run-ladder steps start no stage
#            that would end after it (their runner's stop_by=), so the run ends with whole
#            stages done
#   DRY_RUN  1: print the commands, run nothing
#   PYTHON   the Python that reads STOP_BY (default: this checkout's .venv)
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
BESIDE=$(dirname "$HERE")
R=${ROOT:-$BESIDE/runs-full}
FROM=${FROM:-hub}
DRY_RUN=${DRY_RUN:-0}
STEPS=(hub frames seeds unpaired world_model unpaired_report baselines rest ladder)
declare -A PIN=(
  [run-full]=640d4df  # the hub stages: perception models, native stacks, their blind drives
  [run-p4]=9c6a6c2    # the stitchers' stages: the shared encode stage and its consumers
  [run-wm]=2999e47    # the world_model stitcher
  [run-rest]=e464a1e  # the baselines and every other stage (stop_by=)
  [run-ladder]=8398ad2  # the perception ladder (its sweep's stop_by=)
)
CASES=(case1 case2 case3 case4 case5 case6)
ALL="[$(IFS=,; echo "${CASES[*]}")]"
UNPAIRED=moments,decoder_label,decoder_pseudo,decoder_pseudo_dense,moments_pseudo

if [[ ! " ${STEPS[*]} " =~ " $FROM " ]]; then
  echo "unknown FROM=$FROM; valid steps: ${STEPS[*]}" >&2
  exit 2
fi
DEADLINE=""
STOP=()
if [[ -n ${STOP_BY:-} ]]; then
  DEADLINE=$("${PYTHON:-$HERE/.venv/bin/python}" -c 'import sys, datetime
from torchrl_stitch.schedule import parse_stop_by
when = datetime.datetime.fromtimestamp(parse_stop_by(sys.argv[1]), datetime.timezone.utc)
print(when.strftime("%Y-%m-%dT%H:%M:%SZ"))' "$STOP_BY")
  STOP=("stop_by=$DEADLINE")
fi

run() {  # run WORKTREE ARGS...: python ARGS from the pinned worktree; one retry after 60 s
  local tree=$BESIDE/$1
  shift
  if [[ -n $DEADLINE && $DRY_RUN != 1 ]] && (($(date -u +%s) >= $(date -u -d "$DEADLINE" +%s))); then
    echo "=== $(date -u +%FT%TZ) past STOP_BY ($DEADLINE): the steps left start at the next run"
    exit 0
  fi
  echo "=== $(date -u +%FT%TZ) [$(basename "$tree")] python $*"
  [[ $DRY_RUN == 1 ]] && return 0
  (cd "$tree" && nice -n 19 .venv/bin/python "$@") && return 0
  echo "=== $(date -u +%FT%TZ) retrying once"
  sleep 60
  (cd "$tree" && nice -n 19 .venv/bin/python "$@")
}

due() {  # due STEP: whether STEP is FROM or comes after it
  local step
  for step in "${STEPS[@]}"; do
    [[ $step == "$FROM" ]] && return 0
    [[ $step == "$1" ]] && return 1
  done
}

experiment() {  # experiment WORKTREE OVERRIDES...: the full preset on the shared root
  run "$1" trainers/experiment.py preset=full root="$R" "${@:2}"
}

beside_linear() {  # beside_linear WORKTREE CASES SEEDS KINDS OUT OVERRIDES...: unpaired KINDS
  experiment "$1" "cases=$2" "alignment_cases=$2" "seeds=$3" "stitchers=[linear]" \
    "extra_stitchers=[]" "baseline_cases=[]" "unpaired_stitchers=$4" out_dir="$5" \
    allow_mixed=true "${@:6}"
}

if [[ $DRY_RUN != 1 ]]; then
  echo 19 > /proc/self/autogroup 2> /dev/null || true
  for tree in "${!PIN[@]}"; do
    [[ -d $BESIDE/$tree ]] || git -C "$HERE" worktree add "$BESIDE/$tree" "${PIN[$tree]}"
    if [[ $(git -C "$BESIDE/$tree" rev-parse HEAD) != $(git -C "$HERE" rev-parse "${PIN[$tree]}") ]]; then
      echo "../$tree is not at its pin ${PIN[$tree]}: git -C ../$tree checkout ${PIN[$tree]}" >&2
      exit 2
    fi
    make -C "$BESIDE/$tree" setup
  done
  (cd "$HERE" && .venv/bin/python trainers/experiment.py preset=full root="$R" restore_only=true)
fi

if due hub; then  # the first native stack, the demo's perception models and baselines
  experiment run-full "only=[native/m1]"
  experiment run-full "only=[perception/m2,perception/m6]"
  experiment run-full "only=[native/m6,blind/m6,record/m6]"
  experiment run-full "only=[retrain/case1,finetune/case1,retrain/case5,finetune/case5]"
fi
if due frames; then  # the unpaired kinds against the new side's frames, env seed 0
  for case in case2 case3 case4 case6; do
    run run-p4 trainers/pairs.py preset=full root="$R" "cases=[$case]" \
      "stitchers=[decoder_pseudo,moments]" "pairs=[256,512,1024,null]" "align_weights=[]" \
      out_dir="$R/pairs/unpaired_frames_$case"
  done
fi
if due seeds; then  # every perception model and native stack of env seeds 1 and 2
  experiment run-full "only=[perception/*,native/*,blind/*,record/*,eval/*/direct*]"
fi
if due unpaired; then  # a case and a seed a run: a stop loses at most that run's fits
  for seeds in 0,1 0,1,2; do
    for case in "${CASES[@]}"; do
      beside_linear run-p4 "[$case]" "[$seeds]" "[$UNPAIRED]" \
        "$R/experiment/unpaired_parts/${case}_s${seeds//,/}" executor=ray
    done
  done
fi
if due world_model; then  # it reads the native stack of its seed
  for case in "${CASES[@]}"; do
    beside_linear run-wm "[$case]" "[0,1,2]" "[world_model]" \
      "$R/experiment/world_model_parts/$case" executor=ray
  done
fi
if due unpaired_report; then  # every unpaired kind beside linear, cases 1-6, 3 seeds
  beside_linear run-wm "$ALL" "[0,1,2]" "[$UNPAIRED,world_model]" "$R/experiment/unpaired"
fi
if due baselines; then  # retrain and finetune of cases 1, 5 and 6 on every seed
  experiment run-rest "only=[perception/*,native/*,blind/*,record/*,eval/*/direct*,retrain/*,finetune/*]" \
    "${STOP[@]}"
fi
if due rest; then  # every other stage, as Ray tasks, and the report
  experiment run-rest executor=ray allow_mixed=true "${STOP[@]}"
fi
if due ladder; then
  run run-ladder trainers/ladder.py preset=full root="$R" "seeds=[0,1,2]" "${STOP[@]}"
fi
echo "=== $(date -u +%FT%TZ) done; export from this checkout:" \
  "python -m torchrl_stitch.ledger $R && python -m torchrl_stitch.doc_tables"
