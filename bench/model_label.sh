# Sourced by the dense benches: a model directory's label in tables and
# report paths. A directory named `model` (a run's or an experiment's
# output) takes its parent's name, so runs/a/model and experiments/b/model
# do not share one label; `check_labels DIR...` refuses two models that
# would still share one, before any evaluation runs.
model_label() {
  local d=${1%/}
  if [ "$(basename "$d")" = model ]; then basename "$(dirname "$d")"; else basename "$d"; fi
}
check_labels() {
  local seen=" " m l
  for m in "$@"; do
    l=$(model_label "$m")
    case "$seen" in *" $l "*) echo "$(basename "$0"): two models labelled $l; give directories of distinct names" >&2; exit 1;; esac
    seen="$seen$l "
  done
}
