#!/usr/bin/env bash
# The wheel works on its own: build it from a copy of this checkout, install it (with its
# dependencies) into a fresh venv outside the checkout, and from an empty directory run a short
# headless scenario and serve the web app, whose first frame the checkout's test venv (Playwright
# on Debian's /usr/bin/chromium) must see. Exits non-zero with a message on the first failure.
#
# usage (from anywhere):  bash scripts/wheel_smoke.sh      KEEP=1 keeps the work folder
set -euo pipefail

REPO="$(cd "$(dirname "$0")/.." && pwd)"
TEST_PY="$REPO/.venv/bin/python"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/rhalc-wheel-smoke.XXXXXX")"
VENV="$WORK/venv"
SERVER_PID=""
unset PYTHONPATH  # only the installed wheel may be imported

say() { echo "wheel_smoke: [${SECONDS} s] $*"; }
fail() {
    echo "wheel_smoke: FAILED: $*" >&2
    exit 1
}
cleanup() {
    local status=$?
    if [[ -n "$SERVER_PID" ]] && kill -0 "$SERVER_PID" 2>/dev/null; then
        kill -TERM "$SERVER_PID" 2>/dev/null || true
        for _ in $(seq 50); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$SERVER_PID" 2>/dev/null || true
        wait "$SERVER_PID" 2>/dev/null || true
    fi
    if [[ $status -ne 0 && -f "$WORK/serve.log" ]]; then
        echo "wheel_smoke: the server's output:" >&2
        tail -n 30 "$WORK/serve.log" >&2
    fi
    if [[ "${KEEP:-0}" == 1 ]]; then say "kept $WORK"; else rm -rf "$WORK"; fi
    [[ $status -ne 0 ]] || say "OK (work folder removed)"
    exit $status
}
trap cleanup EXIT
trap 'fail "interrupted"' INT TERM

say "work folder $WORK"
make -C "$REPO" --no-print-directory .venv/.test-installed >/dev/null \
    || fail "could not set up the test venv $REPO/.venv (make .venv/.test-installed)"

# 1. A wheel from a copy of the sources: a stale build/ folder in the checkout must not leak in.
mkdir "$WORK/src"
tar -C "$REPO" --exclude=./.git --exclude=./.venv --exclude=./build --exclude='*.egg-info' \
    --exclude=./out --exclude=./test-artifacts --exclude=__pycache__ -cf - . | tar -C "$WORK/src" -xf - \
    || fail "copying the sources to $WORK/src"
timeout 300 "$TEST_PY" -m pip wheel --quiet --no-deps -w "$WORK/wheelhouse" "$WORK/src" \
    || fail "building the wheel"
WHEEL="$(ls "$WORK"/wheelhouse/rhalc_viz-*.whl)"
"$TEST_PY" - "$WHEEL" <<'PY' || fail "the wheel lacks package data"
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = {"rhalc_viz/tracks/ucb.toml", "rhalc_viz/tracks/upenn.csv", "rhalc_viz/assets/car.glb"}
licensed = any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
missing = sorted(need - names) + ([] if licensed else ["LICENSE"])
if missing:
    sys.exit(f"missing from the wheel: {', '.join(missing)}")
PY
say "built $(basename "$WHEEL") ($(du -k "$WHEEL" | cut -f1) kB)"

# 2. A fresh venv outside the checkout, the wheel and its dependencies from the package index.
python3 -m venv "$VENV" || fail "python3 -m venv (on Debian: apt-get install python3-venv)"
timeout 300 "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-compile "$WHEEL" \
    || fail "installing the wheel and its dependencies into $VENV"
say "installed into $VENV"

# 3. From an empty directory: the package data, then a short headless run.
mkdir "$WORK/empty"
cd "$WORK/empty"
"$VENV/bin/python" - "$VENV" <<'PY' || fail "the installed package does not find its data"
import sys
from pathlib import Path

import rhalc_viz
from rhalc_viz.track import Track, available_tracks
from rhalc_viz.viewer._scene import CAR_GLB

assert Path(rhalc_viz.__file__).is_relative_to(sys.argv[1]), f"imported {rhalc_viz.__file__}, not the wheel"
assert {"ucb", "upenn"} <= set(available_tracks()), available_tracks()
assert CAR_GLB.is_file(), f"{CAR_GLB} is missing"
print(f"wheel_smoke: {Track.from_name('ucb')}, {Track.from_name('upenn')}, car mesh {CAR_GLB.name}")
PY
timeout 180 "$VENV/bin/rhalc-viz" run --scenario online-al --steps 5 --out "$WORK/out" >"$WORK/run.log" 2>&1 \
    || { tail -n 20 "$WORK/run.log" >&2; fail "rhalc-viz run --scenario online-al --steps 5"; }
for f in metrics.json dataset.npz trajectory.csv trajectory.png; do
    [[ -s "$WORK/out/$f" ]] || fail "rhalc-viz run wrote no $f"
done
say "rhalc-viz run: $(tr '\r' '\n' <"$WORK/run.log" | grep -m1 'data points, results')"

# 4. The web app from the wheel, its first frame in headless Chromium.
PORT="$("$VENV/bin/python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
"$VENV/bin/rhalc-viz" serve --port "$PORT" --track ucb >"$WORK/serve.log" 2>&1 &
SERVER_PID=$!
for _ in $(seq 600); do
    grep -q "RHALC viewer at" "$WORK/serve.log" && break
    kill -0 "$SERVER_PID" 2>/dev/null || fail "rhalc-viz serve exited before it was ready"
    sleep 0.1
done
grep -q "RHALC viewer at" "$WORK/serve.log" || fail "rhalc-viz serve was not ready within 60 s"
timeout 120 "$TEST_PY" - "http://127.0.0.1:$PORT" <<'PY' || fail "the app's first frame did not show"
import sys

from rhalc_viz.viewer._browser import open_page

with open_page(sys.argv[1], timeout_s=60) as page:
    errors = [m for m in page.console if m.startswith("pageerror")]
    assert not errors, errors
    print(f"wheel_smoke: first frame of {sys.argv[1]} after {page.first_frame_s:.1f} s")
PY
kill -0 "$SERVER_PID" 2>/dev/null || fail "rhalc-viz serve died while the page was open"
grep -q "a browser connected; the run starts" "$WORK/serve.log" || fail "the run did not start when the page opened"
say "all checks passed"
