#!/usr/bin/env bash
# The A/B bases of studies/gpu_round.sh, as tarballs beside the round's source (.gpu_run, git-excluded):
#   .gpu_run/base.tar (+ base_commit)             part benchab: bench_core at BASE (default f9456d9, the code
#       before issue 19's restructuring), with its benchtools.step_breakdown passing dt to contact_hooks as
#       8669366 does (f9456d9's harness calls it without, so its fractured scene raised TypeError; the engine
#       is f9456d9's, untouched)
#   .gpu_run_extra/labbase.tar (+ labbase_commit) part labab: lab_ucs at LABBASE (default e803269, the last
#       lab-scale run's tree); in .gpu_run_extra because the call that carries the site's second part has no
#       room for it (64 MiB a call)
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
BASE=${1:-f9456d9}; LABBASE=${2:-e803269}
mkdir -p .gpu_run .gpu_run_extra
w=$(mktemp -d); trap 'rm -rf "$w"' EXIT
git archive "$BASE" | tar -x -C "$w"
sed -i 's/contact_before, prologue = contact_hooks(solver.contact, state)$/contact_before, prologue = contact_hooks(solver.contact, state, solver.dt)/' \
  "$w/studies/benchtools.py"
grep -q "contact_hooks(solver.contact, state, solver.dt)" "$w/studies/benchtools.py"
tar -cf .gpu_run/base.tar -C "$w" . && git rev-parse --short "$BASE" > .gpu_run/base_commit
git archive "$LABBASE" > .gpu_run_extra/labbase.tar && git rev-parse --short "$LABBASE" > .gpu_run_extra/labbase_commit
du -sh .gpu_run/base.tar .gpu_run_extra/labbase.tar
