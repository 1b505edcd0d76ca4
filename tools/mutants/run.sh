#!/usr/bin/env bash
# Mutation check for the strengthened tests: each tools/mutants/*.patch breaks the
# product (or the build) in one way that a named test must catch. For each patch: apply it with
# `git apply`, run the test named on its `# test:` line, expect that test to FAIL, revert.
# A mutant the test does not kill is reported as SURVIVED and the script exits 1. Each test is
# first run on the tree as it is and must pass there (else BASELINE FAILS: a kill would mean
# nothing); NO_BASELINE=1 skips that half.
#
#   bash tools/mutants/run.sh                 # every patch
#   bash tools/mutants/run.sh 03-*.patch      # some of them (names inside tools/mutants/)
#
# The tree's own changes are left alone: a patch whose context does not apply is reported
# (NOT APPLIED, exit 1), never forced.
set -u
cd "$(dirname "$0")/../.."
PY=${PYTHON:-.venv/bin/python}
export PYTHON=$PY
dir=tools/mutants
if [ $# -gt 0 ]; then patches=("${@/#/$dir/}"); else patches=("$dir"/*.patch); fi
applied=""
revert() { if [ -n "$applied" ]; then git apply -R "$applied" && applied=""; fi; }
trap 'revert; exit 130' INT TERM
status=0
for patch in "${patches[@]}"; do
    name=$(basename "$patch")
    cmd=$(sed -n 's/^# test: //p' "$patch" | head -1)
    if [ -z "$cmd" ]; then echo "$name: no '# test:' line"; status=1; continue; fi
    if ! git apply --check "$patch" 2>/dev/null; then echo "$name: NOT APPLIED (context changed)"; status=1; continue; fi
    if [ -z "${NO_BASELINE:-}" ] && ! bash -c "$cmd" >"/tmp/mutant-$name.baseline.log" 2>&1; then
        echo "$name: BASELINE FAILS: $cmd fails without the mutation (log /tmp/mutant-$name.baseline.log)"
        status=1
        continue
    fi
    git apply "$patch" && applied=$patch
    start=$(date +%s)
    bash -c "$cmd" >"/tmp/mutant-$name.log" 2>&1
    rc=$?
    revert
    secs=$(( $(date +%s) - start ))
    if [ $rc -ne 0 ]; then
        echo "$name: killed (${secs}s) by: $cmd"
    else
        echo "$name: SURVIVED (${secs}s): $cmd passed with the mutation (log /tmp/mutant-$name.log)"
        status=1
    fi
done
exit $status
