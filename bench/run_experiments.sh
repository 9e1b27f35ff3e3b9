#!/usr/bin/env bash
# Regenerate every result and plot of docs/results.md (section VII of the paper).
#
#   bench/run_experiments.sh --table data/standard.sqlite   # the standard dataset
#   bench/run_experiments.sh --dev                           # small random development table
#   bench/run_experiments.sh --nuse-only                     # experiment 4 only (no table)
#   bench/run_experiments.sh --table T --skip-nuse            # experiments 1-3 only
#   bench/run_experiments.sh --table T --fair-only            # the fair count (issue #12)
#
# Results (JSON, markdown tables, logs) go to $RESULTS (default /tmp/itrs-results);
# figures go to docs/ (the development run writes docs/*_dev.png). Every script prints
# its parameters and progress to the log and its wall time at the end; this script
# prints one line per experiment as it starts and ends. Jobs run single-threaded under
# nice, two at a time (one per core).
#
# Environment overrides: SEEDS (default 10; --dev 5), ENC_EVERY (encoder retrained
# every k tree retrains, default 1 as in the paper; --dev 10), EXTRA (more arguments
# for exp 1-3, appended last, so they win), RED_EXTRA (more for experiment 2 only),
# RESULTS, PY.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
RESULTS=${RESULTS:-/tmp/itrs-results}
EXTRA=${EXTRA:-}
TABLE=
MODE=full
SKIP_NUSE=
while [ $# -gt 0 ]; do
    case "$1" in
        --table) TABLE=$2; shift 2 ;;
        --dev) MODE=dev; shift ;;
        --nuse-only) MODE=nuse; shift ;;
        --skip-nuse) SKIP_NUSE=1; shift ;;
        --fair-only) MODE=fair; shift ;;
        *) echo "unknown argument $1" >&2; exit 2 ;;
    esac
done
mkdir -p "$RESULTS" docs
SUFFIX=
RED_EXTRA=${RED_EXTRA:-}
if [ "$MODE" = dev ]; then
    # Development run: the seeded random table (40 trailers x 30 states), fewer seeds,
    # the encoder retrained every 10th tree retrain, experiment 2 capped at 1500 calls.
    SEEDS=${SEEDS:-5}
    ENC_EVERY=${ENC_EVERY:-10}
    RED_EXTRA=${RED_EXTRA:-"--seeds 3 --max-sims 1500"}
    TABLE=$RESULTS/dev_table.sqlite
    SUFFIX=_dev
    [ -f "$TABLE" ] || $PY -m bench.experiments_common --make-dev-table "$TABLE"
elif [ "$MODE" != nuse ] && [ -z "$TABLE" ]; then
    echo "need --table PATH (or --dev / --nuse-only)" >&2; exit 2
fi
if [ "$MODE" = full ]; then
    # experiment 2 refits the encoder at every iteration: the slowest; 1500 calls cover
    # the levels both methods reach (docs/results.md)
    RED_EXTRA=${RED_EXTRA:-"--max-sims 1500"}
fi
SEEDS=${SEEDS:-10}
ENC_EVERY=${ENC_EVERY:-1}

step() {   # step NAME command...: run one experiment, log to $RESULTS/NAME.log
    local name=$1; shift
    local t0=$SECONDS
    echo "[$(date -u +%H:%M:%S)] $name: $*"
    nice -n 10 "$@" > "$RESULTS/$name.md" 2> "$RESULTS/$name.log" || {
        echo "$name failed, see $RESULTS/$name.log" >&2; tail -20 "$RESULTS/$name.log" >&2; exit 1; }
    echo "[$(date -u +%H:%M:%S)] $name done in $((SECONDS - t0)) s -> $RESULTS/$name.md"
}

if [ "$MODE" != dev ] && [ -z "$SKIP_NUSE" ]; then
    step exp_nuse $PY -m bench.exp_nuse --seeds "$SEEDS" --json "$RESULTS/exp_nuse.json" \
        --plot docs/exp_nuse.png --plot-bounds docs/exp_bounds_synthetic.png
fi
[ "$MODE" = nuse ] && exit 0

# The headline of docs/results.md: every physics run counted outside the trainer, 4
# folds by trailer x 5 seeds; the paper's ITRS beside it on 4 folds x 2 seeds (it
# retrains fully after every iteration: the slowest), both chains at once.
FAIR_BUDGETS=150,200,261,300,400,500,600,700,800,900,1044
fair() {
    bash -c "$(declare -f step); PY=$PY RESULTS=$RESULTS; step fair_count $PY -m bench.fair_count \
        --table $TABLE --folds 4 --seeds 5 --budgets $FAIR_BUDGETS,1500,2000,3000 --ceiling \
        --variants default,naive --json $RESULTS/fair_count.json" & local a=$!
    bash -c "$(declare -f step); PY=$PY RESULTS=$RESULTS; step fair_count_paper $PY -m bench.fair_count \
        --table $TABLE --folds 4 --seeds 2 --budgets $FAIR_BUDGETS --variants paper \
        --json $RESULTS/fair_count_paper.json" & local b=$!
    wait $a && wait $b
    step fair_count_merged $PY -m bench.fair_count --table "$TABLE" --folds 4 --seeds 5 \
        --budgets "$FAIR_BUDGETS" --variants '' \
        --from-json "$RESULTS/fair_count.json,$RESULTS/fair_count_paper.json"
}
if [ "$MODE" = fair ]; then fair; exit 0; fi

COMMON="--table $TABLE --seeds $SEEDS --encoder-retrain-every $ENC_EVERY"
R=$RESULTS
both() {   # both "STEP ARGS" "STEP ARGS": two chains of steps at once, one per core
    bash -c "$(declare -f step); PY=$PY RESULTS=$RESULTS; $1" & local a=$!
    bash -c "$(declare -f step); PY=$PY RESULTS=$RESULTS; $2" & local b=$!
    wait $a && wait $b
}
# Experiment 1: baselines and ITRS curves in parallel, then merged (nothing re-run).
both "step exp_budget_baselines$SUFFIX $PY -m bench.exp_budget $COMMON --methods naive,random \
          --json $R/exp_budget_baselines$SUFFIX.json $EXTRA" \
     "step exp_budget_itrs$SUFFIX $PY -m bench.exp_budget $COMMON --methods itrs --bounds paper,kl \
          --json $R/exp_budget_itrs$SUFFIX.json $EXTRA"
step exp_budget$SUFFIX $PY -m bench.exp_budget $COMMON --methods naive,random,itrs --bounds paper,kl \
    --from-json "$R/exp_budget_baselines$SUFFIX.json,$R/exp_budget_itrs$SUFFIX.json" \
    --json "$R/exp_budget$SUFFIX.json" --plot "docs/exp_budget$SUFFIX.png" $EXTRA
# Experiment 3 reuses experiment 1's ITRS runs as its reward-sensitive curve; Algorithm 4's
# counted transition and experiment 2 run beside it.
both "step exp_ablation$SUFFIX $PY -m bench.exp_ablation $COMMON \
          --from-json $R/exp_budget_itrs$SUFFIX.json:itrs=itrs-reward \
          --json $R/exp_ablation$SUFFIX.json --plot docs/exp_ablation$SUFFIX.png $EXTRA" \
     "step exp_budget_transition$SUFFIX $PY -m bench.exp_budget $COMMON --methods itrs \
          --transition stream --json $R/exp_budget_transition$SUFFIX.json $EXTRA && \
      step exp_reduction$SUFFIX $PY -m bench.exp_reduction $COMMON $RED_EXTRA \
          --json $R/exp_reduction$SUFFIX.json --plot docs/exp_reduction$SUFFIX.png $EXTRA"
[ "$MODE" = full ] && fair
echo "all done; tables in $RESULTS/*.md, figures in docs/"
