# Shared by the pipelines: the environment every stage runs in, and stage(), which skips a stage whose
# completion marker exists, logs it to $RUN/logs/NAME.log and appends its wall seconds and peak resident
# memory (MiB, the largest process of the stage, GNU time's %M) to $RUN/timings.tsv.
# Sourced after RUN is set.
EV=${EVENTVLA:-.venv/bin/eventvla}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
# glibc keeps freed memory instead of returning it (fresh page faults are slow on small VMs), and
# torch gets one thread per core unless told otherwise (oversubscribed threads spin and crawl).
export MALLOC_TRIM_THRESHOLD_=${MALLOC_TRIM_THRESHOLD_:-1073741824} MALLOC_MMAP_THRESHOLD_=${MALLOC_MMAP_THRESHOLD_:-1073741824}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(nproc)}
mkdir -p "$RUN/logs"
TIMINGS="$RUN/timings.tsv"

# stage NAME MARKER CMD...: runs CMD unless MARKER exists.
stage() {
  local name=$1 marker=$2; shift 2
  if [[ -e "$marker" ]]; then
    echo "[$name] done already ($marker)"
    return
  fi
  echo "[$name] $*"
  local start=$SECONDS rss="$RUN/logs/$name.rss" timer=()
  [[ -x /usr/bin/time ]] && timer=(/usr/bin/time -q -f %M -o "$rss")
  "${timer[@]}" "$@" 2>&1 | tee "$RUN/logs/$name.log"
  local kib
  kib=$(tail -n 1 "$rss" 2>/dev/null || true)
  printf '%s\t%d\t%s\n' "$name" $((SECONDS - start)) "$( [[ $kib =~ ^[0-9]+$ ]] && echo $((kib / 1024)) )" >> "$TIMINGS"
}

# estimator_stages EVENTS_DIR POLICY [train-decoder overrides...]: the event decoder on EVENTS_DIR, its
# per-task thresholds and the bundle of POLICY with them, into $RUN (the embedded run and a lever's budget
# point run the same three stages; the presets' DECODER and CALIBRATE come first, the overrides last).
estimator_stages() {
  local events=$1 policy=$2; shift 2
  stage train-decoder "$RUN/decoder/_SUCCESS" $EV train-decoder "${DECODER[@]}" "$@" events_dir="$events" \
    output_dir="$RUN/decoder"
  stage calibrate "$RUN/calibration/_SUCCESS" $EV calibrate "${CALIBRATE[@]}" decoder_dir="$RUN/decoder" \
    events_dir="$events" output_dir="$RUN/calibration" thresholds="$RUN/thresholds.json"
  stage export "$RUN/bundle/_SUCCESS" $EV export policy_dir="$policy" decoder_dir="$RUN/decoder" \
    thresholds="$RUN/thresholds.json" output_dir="$RUN/bundle"
}
