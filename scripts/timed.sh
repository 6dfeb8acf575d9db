# Sourced by scripts/test.sh and scripts/cross.sh: `timed NAME CMD...` prints "+ CMD", runs it and appends its
# wall time under NAME to the array `timings`, which the caller prints when it is done.
timings=()
timed() {
  local name=$1 t0=$SECONDS
  shift
  echo "+ $*"
  "$@"
  timings+=("$(printf '%6ss  %s' $((SECONDS - t0)) "$name")")
}
