# Shared by the scripts/faults3/*.sh parts (sourced in a fresh temporary folder).
# r ITEM CMD...: print "ITEM | exit CODE | first stderr line that is not a warning".
r() { local item="$1"; shift; local err code; err=$( "$@" 2>&1 >/dev/null ); code=$?; echo "$item | exit $code | $(echo "$err" | grep -v '^warning' | head -1)"; }
