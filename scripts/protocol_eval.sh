#!/usr/bin/env bash
# The test evaluation of docs/protocol.md ("Test evaluation"), run once, after every choice is
# made and committed: for each training seed k, every method's models/<SCENARIO>/<method>/seed<k>.pt
#   - the paper's attack (projected BIM-20, eps 0.1, intent loss): 5 conditions x 50 episodes
#     on the test seeds 30000-30049             -> results/protocol/<SCENARIO>/paper/seed<k>
#   - held-out 1: BIM-50, KL loss, uniform random start in the whole eps ball at eps 0.1, on
#     "attack on all"                            -> results/protocol/<SCENARIO>/bim50_kl/seed<k>
#   - held-out 2: BIM-20 (intent) at eps 0.15 on "attack on all"
#                                                -> results/protocol/<SCENARIO>/eps0.15/seed<k>
#   - only with ATTACKS=channel: the V2V and message attacks (amendment of 2026-12-24)
#                                                -> results/protocol/<SCENARIO>/channel/seed<k>
# then the mean and spread over seeds (trainer.aggregate) and the comparison rule's verdicts
# (trainer.verdicts) of each attack. Every evaluation resumes where it stopped (--resume), so
# the script can be stopped and started again; `--dry-run` prints the commands only.
#
#   bash scripts/protocol_eval.sh S1          # MAPPO, risk-only, R-CCMARL, ERNIE
#   bash scripts/protocol_eval.sh S2          # R-CCMARL, ERNIE
#
# Options through the environment: SEEDS ("0 1 2"), ATTACKS ("paper bim50_kl eps0.15": which of
# the three to run, e.g. the cheap ones first: the KL attack rarely ends an episode early, so
# its episodes run to the 300-tick limit: with --batch 8 on one core, 8 of them took about
# 9.5 min, 1.9 s a tick, on 2026-12-25, where the paper's attack takes minutes), REUSE (an
# episode archive, e.g. docs/episodes/S1.jsonl.gz: episodes it holds are read back instead of
# run, so the committed tables come back without running one), THREADS (1),
# BATCH (8: the protocol's), OUT (results/protocol). Needs `source ros_ws/env.sh`.
set -euo pipefail

scenario="${1:?usage: protocol_eval.sh S1|S2 [--dry-run]}"
dry=0
[[ "${2:-}" == "--dry-run" ]] && dry=1
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
: "${SEEDS:=0 1 2}" "${ATTACKS:=paper bim50_kl eps0.15}" "${THREADS:=1}" "${BATCH:=8}"
: "${OUT:=results/protocol}" "${REUSE:=}"
case "$scenario" in
  S1) methods=(mappo risk_only rccmarl ernie); labels=(MAPPO risk-only R-CCMARL ERNIE)
      pairs=(R-CCMARL:MAPPO R-CCMARL:risk-only risk-only:MAPPO R-CCMARL:ERNIE) ;;
  S2) methods=(rccmarl ernie); labels=(R-CCMARL ERNIE); pairs=(R-CCMARL:ERNIE) ;;
  *) echo "protocol_eval: scenario must be S1 or S2, got '$scenario'" >&2; exit 2 ;;
esac
# the protocol's test seeds and attacks (docs/protocol.md); nothing here is a tuning knob
test_seed=30000
episodes=50
declare -A attack=(
  [paper]="--conditions none,agent1,agent2,agent3,all --iterations 20 --eps 0.1 --loss intent"
  [bim50_kl]="--conditions all --iterations 50 --eps 0.1 --loss kl --random-start 0.1"
  [eps0.15]="--conditions all --iterations 20 --eps 0.15 --loss intent"
  # not the comparison's: the V2V and message attacks (docs/protocol.md, amendment of
  # 2026-12-24), run with ATTACKS=channel; its camera attack (camera_v2v_all) is the paper's
  [channel]="--conditions none,v2v1,v2v2,v2v3,v2v_all,camera_v2v_all,drop_all,silent_all --iterations 20 --eps 0.1 --loss intent --v2v-eps 0.5 --v2v-iterations 10 --v2v-loss intent --drop-p 0.5"
)

run() {
  echo "+ $*"
  if (( ! dry )); then "$@"; fi
}

for k in $SEEDS; do
  ckpts=()
  for m in "${methods[@]}"; do
    path="models/$scenario/$m/seed$k.pt"
    if [[ ! -f "$path" ]] && (( ! dry )); then
      echo "protocol_eval: $path is missing: ship every run of the protocol first" >&2; exit 2
    fi
    ckpts+=("$path")
  done
  for name in $ATTACKS; do
    [[ -n "${attack[$name]:-}" ]] || { echo "protocol_eval: unknown attack '$name' in ATTACKS" >&2; exit 2; }
    out="$OUT/$scenario/$name/seed$k"
    resume=()
    [[ -d "$out" ]] && resume=(--resume)
    [[ -n "$REUSE" ]] && resume+=(--reuse "$REUSE")
    # shellcheck disable=SC2086  # the attack's options are words on purpose
    run python -m trainer.evaluate --checkpoints "${ckpts[@]}" --labels "${labels[@]}" \
      --scenario "$scenario" --episodes "$episodes" --seed "$test_seed" ${attack[$name]} \
      --batch "$BATCH" --threads "$THREADS" --no-progress --out "$out" "${resume[@]}"
  done
done
for name in $ATTACKS; do
  results=()
  for k in $SEEDS; do results+=("$OUT/$scenario/$name/seed$k"); done
  run python -m trainer.aggregate --results "${results[@]}" \
    --out "$OUT/$scenario/$name/aggregate" --overwrite
  run python -m trainer.verdicts --results "${results[@]}" --pairs "${pairs[@]}" \
    --out "$OUT/$scenario/$name/verdicts" --overwrite
  if [[ "$name" == channel ]]; then  # each method against itself: clean, and no channel
    for base in none silent_all; do
      run python -m trainer.verdicts --results "${results[@]}" --effects-of "$base" \
        --out "$OUT/$scenario/$name/effects_$base" --overwrite
    done
  fi
done
