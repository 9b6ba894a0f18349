# SPDX-License-Identifier: Apache-2.0
# Shared helpers for the tool tests (sourced).

fail() { echo "FAIL: $*" >&2; exit 1; }

# expect_error TOOL WANT ARGS...: TOOL ARGS must exit non-zero with exactly one line on stderr
# containing WANT. Leaves stdout.txt and stderr.txt for further checks.
expect_error() {
  local tool=$1 want=$2; shift 2
  local name rc
  name=$(basename "$tool")
  set +e
  "$tool" "$@" >stdout.txt 2>stderr.txt
  rc=$?
  set -e
  [ $rc -ne 0 ] || fail "$name $* exited 0"
  [ "$(wc -l < stderr.txt)" -eq 1 ] || fail "$name $* printed $(wc -l < stderr.txt) error lines: $(cat stderr.txt)"
  grep -qF -- "$want" stderr.txt || fail "$name $* error lacks '$want': $(cat stderr.txt)"
}
