#!/usr/bin/env bash
# The quick end-to-end reproduction (README "Two commands"), stage by stage:
#   01 collect expert demonstrations -> 02 preprocess -> 03 train SO-TA (quick preset)
#   -> 04 evaluate on held-out seeds -> 05 explain one held-out episode,
# then a final report with each stage's share of the wall time. The task is peg unless
# TASK says otherwise (TASK=connector or TASK=erase: the same stages, with the task's
# recipe flags below; each task's recipe adds one stage, its encoder pretraining).
#
#   bash reproduce.sh              # the quick reproduction (SO-TA only)
#   TASK=connector bash reproduce.sh cutoff
#                                  # then the cutoff-and-reset wrapper (Sec. VII-C) live
#                                  # on the next EVAL_EPISODES seeds, its cutoff selected
#                                  # by bootstrapping the single-attempt evaluation
#   bash reproduce.sh baselines    # then CA and concatenation on the same data and
#                                  # seeds, and the SO-TA checkpoint with force / image
#                                  # zero-masked at evaluation (longer)
#   bash reproduce.sh experiments  # then tools/experiments.py: fusion comparison,
#                                  # modality ablation, visual perturbation, interpretability
#                                  # and their report in $RUNS/experiments (much longer)
#
# Every stage is resumable: rerunning the script skips what is already on disk.
# Knobs (environment variables): TASK (a name in 01_collect.TASKS: peg, connector, erase), EPISODES (demonstrations), EVAL_EPISODES (rollouts),
# EVAL_SEED (first held-out seed), IMAGE_SIZE, DATA, RUNS, STEPS (training steps; empty
# keeps the preset's), ENCODER_STEPS (the encoder pretraining of the tasks that have one), PY (python
# interpreter); for experiments also EXPLAIN_EPISODES,
# VIDEOS=0, TIMEOUT, N_INFER, TRAIN_THREADS (tools/experiments.py --help).
set -euo pipefail
cd "$(dirname "$0")"

PY=${PY:-.venv/bin/python}
EPISODES=${EPISODES:-200}
EVAL_EPISODES=${EVAL_EPISODES:-200}
EVAL_SEED=${EVAL_SEED:-1000}
IMAGE_SIZE=${IMAGE_SIZE:-80}
TASK=${TASK:-peg}
DATA=${DATA:-data/$TASK}
RUNS=${RUNS:-runs}
STEPS=${STEPS:-}
ENCODER_STEPS=${ENCODER_STEPS:-1500}
WORKERS=${WORKERS:-2}
MODE=${1:-quick}
# MODE and TASK are checked before anything under $RUNS or $DATA is touched
case "$MODE" in quick|baselines|experiments|cutoff) ;; *) echo "error: unknown mode '$MODE' (use: quick, baselines, experiments, cutoff)" >&2; exit 2;; esac
"$PY" -c "import importlib, sys; T = importlib.import_module('01_collect').TASKS; sys.argv[1] in T or sys.exit(f\"error: unknown TASK '{sys.argv[1]}' (01_collect.TASKS: {', '.join(T)})\")" "$TASK" || exit 2

TIMES_FILE="$RUNS/reproduce_times.tsv"
mkdir -p "$RUNS"
: > "$TIMES_FILE.new"
stage() {  # stage NAME COMMAND... : run, time, and record the stage
  local name=$1; shift
  echo; echo "=== [$name] $*"
  local t0=$SECONDS
  "$@"
  echo -e "$name\t$((SECONDS - t0))" >> "$TIMES_FILE.new"
  # and in an append-only log that survives an interrupted run: the stages of a run
  # resumed over several sittings add up there (the report shows only the last sitting)
  echo -e "$(date -u +%FT%TZ)\t$TASK\t$MODE\t$name\t$((SECONDS - t0))" >> "$RUNS/reproduce_times.log"
  echo "=== [$name] done in $((SECONDS - t0)) s"
}
# ---- the task's recipe: what each stage needs beyond the peg's quick preset ----------
# Each flag is a lever measured in docs/notebook/ (docs/choices.md lists them); a new task
# starts with none and adds the ones its measurements call for (docs/adding_a_task.md).
COLLECT_FLAGS=(); PRE_FLAGS=(); TRAIN_FLAGS=(); ENCODER=""; ENCODER_FLAGS=()
case "$TASK" in
  peg)
    # The peg starts 20-40 mm from the hole, where touch alone no longer finds it: the
    # policy has to see where the hole is. DART recovery kicks in the approach (2 mm; the
    # first move is always kicked), so that the pose history never says where to go.
    COLLECT_FLAGS=(--recovery-noise-mm 2)
    # an encoder pretrained to regress, from one frame, the demonstration's own future
    # displacement (its last TCP xy minus the current one: recorded poses only, no scene
    # state), frozen while the policy trains; being frozen, its tokens of every frame are
    # computed once, at 4 augmentation shifts (03_train --feature-cache), not every step
    ENCODER="$RUNS/${TASK}_encoder/encoder.pt"
    ENCODER_FLAGS=(--labels demo-end)
    TRAIN_FLAGS=(--init-encoder "$ENCODER" --freeze-encoder --feature-cache 4)
    STEPS=${STEPS:-4800};;
  connector)
    # DART recovery kicks (2 mm in the approach, 0.5 mm in the touch search), so that
    # after a kick only the image says where the socket is
    COLLECT_FLAGS=(--recovery-noise-mm 2 --search-noise-mm 0.5)
    # the last 15 windows of each demonstration, so that some window observes the seat
    # press; the TCP's height as a pose input: from the off-axis wrist camera the
    # socket's x and the hand's height look alike (diagnostics/parallax.py); and a
    # 12-step observation window instead of the paper's 8 (the model takes it from the
    # dataset): with 8 the approach stalled beside the socket on 6 of 100 tuning seeds,
    # with 12 on none (94/100 -> 98/100; with 4, 74/100)
    PRE_FLAGS=(--pad-after 15 --extra height --T-w 12)
    # an encoder pretrained on the demonstration's own future displacement (its last TCP
    # xy, the plug seated, minus the current one: recorded poses only), through a head
    # affine in the TCP's height, so that the features need only say where the socket is
    # in the image and not guess the height that the off-axis view confounds with x;
    # frozen while the policy trains, its tokens cached at 4 augmentation shifts
    ENCODER="$RUNS/${TASK}_encoder/encoder.pt"
    ENCODER_FLAGS=(--labels demo-end --height-head)
    TRAIN_FLAGS=(--start-weight 4 --init-encoder "$ENCODER" --freeze-encoder --feature-cache 4);;
  erase)
    # the last 15 windows of each demonstration: the expert lifts within 10 steps of the
    # last mark, so without them no window observes a clean surface and the moment to
    # lift (docs/notebook/erase.md, "the retreat was never in the training windows").
    # The press as its own action column, the target's z minus the measured TCP's: in
    # contact it sets the force, which the increments carried only as a running sum.
    PRE_FLAGS=(--pad-after 15 --extra lead_z --T-w 12)
    # an encoder pretrained on the demonstration's own future displacement (its last TCP
    # xy minus the current one) over the approach and the wiping frames, frozen, its
    # tokens cached at 4 augmentation shifts
    ENCODER="$RUNS/${TASK}_encoder/encoder.pt"
    ENCODER_FLAGS=(--labels demo-end --phases 0,1)
    TRAIN_FLAGS=(--init-encoder "$ENCODER" --freeze-encoder --feature-cache 4);;
esac
steps_flag=(); [ -n "$STEPS" ] && steps_flag=(--steps "$STEPS")

train_and_eval() {  # train_and_eval FUSION
  local f=$1
  stage "train_$f" "$PY" 03_train.py --data "$DATA/dataset.npz" --fusion "$f" --preset quick \
        --out "$RUNS/${TASK}_$f" "${steps_flag[@]}" "${TRAIN_FLAGS[@]}" --resume
  stage "eval_$f" "$PY" 04_rollout.py --ckpt "$RUNS/${TASK}_$f/ckpt.pt" --episodes "$EVAL_EPISODES" \
        --seed "$EVAL_SEED" --workers "$WORKERS" --out "$RUNS/${TASK}_$f/eval"
}

stage collect "$PY" 01_collect.py --task "$TASK" --episodes "$EPISODES" --out "$DATA" --seed 0 \
      --workers "$WORKERS" --image-size "$IMAGE_SIZE" "${COLLECT_FLAGS[@]}"
stage preprocess "$PY" 02_preprocess.py --raw "$DATA" --out "$DATA/dataset.npz" --image-size "$IMAGE_SIZE" \
      "${PRE_FLAGS[@]}"
# the encoder learns from the first training episodes, as many as 85% of the
# demonstrations (02_preprocess holds out a tenth): 170 of the 180 training episodes of
# 200, the number every recorded result used
ENCODER_TRAIN=$((EPISODES * 17 / 20))
if [ -n "$ENCODER" ] && [ ! -f "$ENCODER" ]; then
  stage pretrain_encoder "$PY" lib/vision_probe.py --data "$DATA/dataset.npz" --init --supervised "$ENCODER_STEPS" \
        --readout mean --train-episodes "$ENCODER_TRAIN" --save-encoder "$ENCODER" "${ENCODER_FLAGS[@]}"
fi
train_and_eval sota
# Explain a validation episode (never trained on): the dataset records the split.
EXPLAIN_EP=$("$PY" -c "import importlib,sys; d=importlib.import_module('02_preprocess').load_dataset(sys.argv[1]); print(d.meta['val_episodes'][0])" "$DATA/dataset.npz")
stage explain "$PY" 05_explain.py --ckpt "$RUNS/${TASK}_sota/ckpt.pt" --episode "$EXPLAIN_EP" \
      --out "$RUNS/${TASK}_sota/explain"

if [ "$MODE" = baselines ]; then
  train_and_eval ca
  train_and_eval concat
  stage eval_sota_mask_force "$PY" 04_rollout.py --ckpt "$RUNS/${TASK}_sota/ckpt.pt" --episodes "$EVAL_EPISODES" \
        --seed "$EVAL_SEED" --workers "$WORKERS" --mask force --out "$RUNS/${TASK}_sota/eval_mask_force"
  stage eval_sota_mask_image "$PY" 04_rollout.py --ckpt "$RUNS/${TASK}_sota/ckpt.pt" --episodes "$EVAL_EPISODES" \
        --seed "$EVAL_SEED" --workers "$WORKERS" --mask image --out "$RUNS/${TASK}_sota/eval_mask_image"
  stage compare "$PY" 04_rollout.py --compare "$RUNS/${TASK}_sota/eval" "$RUNS/${TASK}_ca/eval" "$RUNS/${TASK}_concat/eval" \
        "$RUNS/${TASK}_sota/eval_mask_force" "$RUNS/${TASK}_sota/eval_mask_image" --out "$RUNS/compare"
fi
if [ "$TASK" != peg ]; then   # the policy beside its expert: rates, time densities, task metrics
  stage task_report "$PY" lib/task_report.py --data "$DATA" --eval "$RUNS/${TASK}_sota/eval" \
        --out "$RUNS/${TASK}_sota/report"
fi
if [ "$MODE" = cutoff ]; then
  # held-out seeds after the evaluation's: the cutoff is selected on those, tested on these
  stage cutoff "$PY" 04_rollout.py --ckpt "$RUNS/${TASK}_sota/ckpt.pt" --episodes "$EVAL_EPISODES" \
        --seed "$((EVAL_SEED + EVAL_EPISODES))" --workers "$WORKERS" --cutoff auto \
        --cutoff-from "$RUNS/${TASK}_sota/eval" --out "$RUNS/${TASK}_sota/eval_cutoff"
  stage task_report_cutoff "$PY" lib/task_report.py --data "$DATA" --eval "$RUNS/${TASK}_sota/eval" \
        "$RUNS/${TASK}_sota/eval_cutoff" --out "$RUNS/${TASK}_sota/report"
fi
if [ "$MODE" = experiments ]; then
  stage experiments "$PY" tools/experiments.py --data "$DATA/dataset.npz" --runs "$RUNS" \
        --episodes "$EVAL_EPISODES" --seed "$EVAL_SEED" --workers "$WORKERS" "${steps_flag[@]}" \
        "${TRAIN_FLAGS[@]}"
fi
mv "$TIMES_FILE.new" "$TIMES_FILE"

# ---- final report -------------------------------------------------------------------
"$PY" - "$DATA" "$RUNS" "$TIMES_FILE" "$TASK" <<'EOF'
import json, sys, os
data, runs, times_file, task = sys.argv[1:5]
expert = json.load(open(os.path.join(data, "summary.json")))
print(f"\n================ SO-TA quick reproduction on {task}: report ================")
print(f"expert: {expert['successes']}/{expert['attempts']} attempts succeeded "
      f"({100 * expert['expert_success_rate']:.1f}%), {expert['episodes']} demonstrations")
for name in (f"{task}_sota/eval", f"{task}_ca/eval", f"{task}_concat/eval",
             f"{task}_sota/eval_mask_force", f"{task}_sota/eval_mask_image",
             f"{task}_sota/eval_cutoff"):
    p = os.path.join(runs, name, "summary.json")
    if not os.path.exists(p):
        continue
    s = json.load(open(p))
    mean_t = s.get("success_time_mean_s"); med_t = s.get("success_time_median_s")
    print(f"{name:28s} success {s['successes']}/{s['n']} = {100 * s['success_rate']:.1f}% "
          f"(95% Wilson {100 * s['ci_low']:.1f}-{100 * s['ci_high']:.1f}%), "
          f"success-only time mean {mean_t if mean_t is None else round(mean_t, 1)} s, "
          f"median {med_t if med_t is None else round(med_t, 1)} s, failures {s.get('failures', {})}")
    if name.endswith("eval_cutoff") and s.get("success_time_p99_s") is not None:
        cfg = json.load(open(os.path.join(runs, name, "eval_config.json")))
        pred = json.load(open(os.path.join(runs, f"{task}_sota/eval/cutoff.json")))
        print(f"{'':28s} live cutoff {cfg['cutoff_s']:g} s: total time-to-success p99 "
              f"{s['success_time_p99_s']:.1f} s at {100 * s['success_rate']:.1f}% (bootstrap "
              f"predicted p99 {pred['p_s']:.1f} s at {100 * pred['success_rate']:.1f}%)")
    if s.get("final_offset_mm_median") is not None:
        print(f"{'':28s} lateral offset from the hole (analysis only), median: start "
              f"{s['start_offset_mm_median']:.2f} mm -> end {s['final_offset_mm_median']:.2f} mm")
rows = [l.rstrip("\n").split("\t") for l in open(times_file) if l.strip()]
total = sum(int(r[1]) for r in rows) or 1
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")),
           "unknown CPU") if os.path.exists("/proc/cpuinfo") else "unknown CPU"
flags = next((l.split() for l in open("/proc/cpuinfo") if l.startswith("flags")), []) \
    if os.path.exists("/proc/cpuinfo") else []
isa = "AMX bf16" if "amx_bf16" in flags else ("AVX-512" if "avx512f" in flags else
                                              ("AVX2" if "avx2" in flags else "no AVX2"))
print(f"\nmachine: {cpu}, {os.cpu_count()} cores, {isa}")
# The same CPU name covers hosts of different speeds: the training's own throughput says
# which one this was (docs/benchmarks.md gives tools/bench.py train's figures)
mpath = os.path.join(runs, f"{task}_sota", "metrics.jsonl")
sps = sorted(r["samples_per_s"] for r in (json.loads(l) for l in open(mpath) if l.strip())
             if r.get("samples_per_s")) if os.path.exists(mpath) else []
if sps:
    print(f"training speed: median {sps[len(sps) // 2]:.0f} samples/s over {len(sps)} logged intervals")
print(f"wall time {total / 60:.1f} min; share by stage:")
for name, sec in rows:
    print(f"  {name:22s} {int(sec):6d} s  {100 * int(sec) / total:5.1f}%")
print(f"\nlearning curve (success and vision probe vs training samples; docs/notebook/peg.md has "
      f"the measured one): .venv/bin/python diagnostics/learning_curve.py --run {runs}/{task}_sota "
      f"--data {data}/dataset.npz  (kept checkpoints {runs}/{task}_sota/ckpt_*.pt)")
print(f"\nfigures: {runs}/{task}_sota/eval (success bar, time KDE), {runs}/{task}_sota/explain "
      f"(heatmaps, ratios), {data} (contact sheet)")
if os.path.exists(os.path.join(runs, "experiments", "experiments.md")):
    print(f"experiments: {runs}/experiments/experiments.md (tables, McNemar, figures, videos)")
EOF
