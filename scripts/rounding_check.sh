#!/usr/bin/env bash
# The suite under another machine's rounding, on this one. numpy's and scipy's bundled OpenBLAS pick
# their kernels at run time: OPENBLAS_CORETYPE and the thread count change the last bits of the same
# computation, as another CPU, BLAS build or release would; so does the CPU numba compiles the
# controller's kernels for (NUMBA_CPU_NAME=generic: no AVX, no FMA; its first run recompiles them,
# ~20 s). Every test must give the same verdict under each. A developer runs this before stopping (`make rounding-check`); CI keeps the machine's
# own environment.
#
# usage (from the checkout, after `make .venv/.test-installed`):
#   bash scripts/rounding_check.sh                    every test but the browser ones
#   CORETYPES="Prescott Zen" THREADS=2 NUMBA_CPU=host bash scripts/rounding_check.sh tests/control/test_qp.py
# Each combination of CORETYPES (default Sandybridge Haswell) and THREADS (default 1 2) runs the
# tests once (about 2 minutes each on two idle cores), with numba compiling for NUMBA_CPU (default
# generic; host = this CPU); exits non-zero if any combination failed.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
CORETYPES=${CORETYPES:-"Sandybridge Haswell"}
THREADS=${THREADS:-"1 2"}
NUMBA_CPU=${NUMBA_CPU:-generic}
if [ $# -eq 0 ]; then
    set -- -m "not browser"
fi
LOG_DIR=$(mktemp -d "${TMPDIR:-/tmp}/rhalc-rounding.XXXXXX")
status=0
summary=()
for core in $CORETYPES; do
    for threads in $THREADS; do
        log="$LOG_DIR/$core-$threads.log"
        echo "rounding_check: OPENBLAS_CORETYPE=$core OPENBLAS_NUM_THREADS=$threads NUMBA_CPU_NAME=$NUMBA_CPU ..."
        OPENBLAS_CORETYPE=$core OPENBLAS_NUM_THREADS=$threads NUMBA_CPU_NAME=$NUMBA_CPU \
            "$PY" -m pytest -q -p no:cacheprovider "$@" >"$log" 2>&1
        rc=$?
        # the kernel OpenBLAS really chose (an unknown core type falls back without a word)
        chosen=$(OPENBLAS_CORETYPE=$core "$PY" -c \
            "import numpy, threadpoolctl; print(threadpoolctl.threadpool_info()[0].get('architecture'))")
        line="$core ($chosen), $threads thread(s), numba for $NUMBA_CPU: $(tail -n 1 "$log")"
        summary+=("$line")
        echo "rounding_check: $line"
        if [ $rc -ne 0 ]; then
            status=1
            grep -E '^(FAILED|ERROR) ' "$log" | sed 's/^/    /'
        fi
    done
done
echo
echo "rounding_check: summary (logs in $LOG_DIR)"
printf '  %s\n' "${summary[@]}"
exit $status
