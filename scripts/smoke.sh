#!/usr/bin/env bash
# Smoke-test a running MMRNet service with curl only (CI, or after a deploy).
#
#   scripts/smoke.sh URL [RGB_PNG DEPTH_PNG]
#   scripts/smoke.sh http://127.0.0.1:8000
#
# Checks, in order: /healthz, /readyz (polled up to SMOKE_READY_TIMEOUT seconds, default 120),
# /v1/model, POST /v1/segment with the sample scene (tests/data/sample/rgb.png + depth.png) and
# its JSON, POST /v1/segment/overlay (a PNG), a bad upload answered 4xx (never 5xx), the
# dashboard data (/v1/requests), GET /dashboard, and a /metrics scrape with mmrnet_ series.
# Exits non-zero at the first failure. Needs curl and python3 (for the JSON checks).
# MMRNET_API_KEY, when set, is sent as X-API-Key. SMOKE_MAX_TIME: per-request limit (default 30).
set -euo pipefail

usage() { echo "usage: $0 URL [RGB_PNG DEPTH_PNG]" >&2; exit 2; }
[[ $# -ge 1 && $# -ne 2 && $# -le 3 ]] || usage

here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
url=${1%/}
rgb=${2:-$here/tests/data/sample/rgb.png}
depth=${3:-$here/tests/data/sample/depth.png}
ready_timeout=${SMOKE_READY_TIMEOUT:-120}
max_time=${SMOKE_MAX_TIME:-30}

for f in "$rgb" "$depth"; do
    [[ -f $f ]] || { echo "FAIL: sample image $f not found" >&2; exit 2; }
done

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

auth=()
if [[ -n ${MMRNET_API_KEY:-} ]]; then auth=(-H "X-API-Key: $MMRNET_API_KEY"); fi

pass() { echo "ok    $*"; }
fail() { echo "FAIL  $*" >&2; [[ -s $work/body ]] && head -c 600 "$work/body" >&2 && echo >&2; exit 1; }

# request METHOD PATH [curl args...]: body in $work/body, headers in $work/headers; prints code.
request() {
    local method=$1 path=$2
    shift 2
    curl --silent --show-error --max-time "$max_time" -X "$method" "${auth[@]}" \
        -o "$work/body" -D "$work/headers" -w '%{http_code}' "$@" "$url$path" || echo 000
}

# json_check PYTHON_EXPR_BLOCK: runs assertions on the JSON in $work/body (bound to `d`).
json_check() {
    python3 - "$work/body" "$1" <<'PY'
import json, sys
with open(sys.argv[1], encoding="utf-8") as f:
    d = json.load(f)
try:
    exec(sys.argv[2], {"d": d})
except AssertionError as exc:
    print(f"assertion failed: {exc}", file=sys.stderr)
    sys.exit(1)
PY
}

# 1. liveness
code=$(request GET /healthz)
[[ $code == 200 ]] || fail "GET /healthz answered $code"
pass "GET /healthz"

# 2. readiness, polled: the model loads and warms up after the process starts
deadline=$((SECONDS + ready_timeout))
while :; do
    code=$(request GET /readyz)
    [[ $code == 200 ]] && break
    (( SECONDS < deadline )) || fail "GET /readyz still $code after ${ready_timeout}s"
    sleep 1
done
pass "GET /readyz"

# 3. the model
code=$(request GET /v1/model)
[[ $code == 200 ]] || fail "GET /v1/model answered $code"
json_check '
assert d["name"] and d["version"], d
assert d["ready"] is True, "model not ready"
assert d["input_height"] > 0 and d["input_width"] > 0
' || fail "GET /v1/model JSON"
pass "GET /v1/model"

# 4. segment the sample scene
code=$(request POST /v1/segment -F "rgb=@$rgb;type=image/png" -F "depth=@$depth;type=image/png")
[[ $code == 200 ]] || fail "POST /v1/segment answered $code"
json_check '
assert d["request_id"], "no request_id"
assert d["mode"] == "fused", "mode " + d["mode"] + ": both images were sent"
for m in ("rgb", "depth"):
    assert d["health"][m]["status"] == "ok", (m, d["health"][m])
assert d["image"]["width"] > 0 and d["image"]["height"] > 0
assert isinstance(d["objects"], list) and d["n_objects"] == len(d["objects"])
assert d["n_unsafe"] == sum(not o["pick_safe"] for o in d["objects"])
w, h = d["image"]["width"], d["image"]["height"]
for o in d["objects"]:
    assert 0.0 <= o["score"] <= 1.0, o["score"]
    x0, y0, x1, y1 = o["box"]
    assert -1 <= x0 <= x1 <= w + 1 and -1 <= y0 <= y1 <= h + 1, o["box"]
    assert o["mask"]["size"] == [h, w] and isinstance(o["mask"]["counts"], str)
    assert isinstance(o["pick_safe"], bool) and isinstance(o["reasons"], list)
    assert o["pick_safe"] == (not o["reasons"]), o
    assert o["mc"] is not None and 0.0 <= o["mc"]["mask"] <= 1.0 and 0.0 <= o["mc"]["box"] <= 1.0
if d["objects"]:
    assert d["image_mc"] is not None, "fused mode with objects must have an image MC"
    assert 0.0 <= d["image_mc"]["box"] <= 1.0 and 0.0 <= d["image_mc"]["mask"] <= 1.0
assert d["timings_ms"]["total"] > 0, d["timings_ms"]
print("      objects:", d["n_objects"], "unsafe:", d["n_unsafe"], "image MC:", d["image_mc"])
' || fail "POST /v1/segment JSON"
request_id=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["request_id"])' "$work/body")
pass "POST /v1/segment (request $request_id)"

# 5. the overlay PNG
code=$(request POST /v1/segment/overlay -F "rgb=@$rgb;type=image/png" -F "depth=@$depth;type=image/png")
[[ $code == 200 ]] || fail "POST /v1/segment/overlay answered $code"
grep -qi '^content-type: image/png' "$work/headers" || fail "overlay is not image/png"
[[ $(head -c 8 "$work/body" | od -An -tx1 | tr -d ' \n') == 89504e470d0a1a0a ]] \
    || fail "overlay body is not a PNG"
pass "POST /v1/segment/overlay"

# 6. bad input is a client error with the error JSON, never a 5xx
printf 'not an image' >"$work/bad.png"
code=$(request POST /v1/segment -F "rgb=@$work/bad.png;type=image/png")
[[ $code =~ ^4[0-9][0-9]$ ]] || fail "a corrupt upload answered $code, expected 4xx"
json_check 'assert d["error"]["code"] and d["error"]["message"], d' || fail "error JSON"
pass "corrupt upload -> $code"

# 7. the dashboard and its data
code=$(request GET "/v1/requests?limit=5")
[[ $code == 200 ]] || fail "GET /v1/requests answered $code"
json_check "
ids = [r['id'] for r in d['requests']]
assert '$request_id' in ids, f'request $request_id not in the window: {ids}'
" || fail "GET /v1/requests JSON"
code=$(request GET /dashboard)
[[ $code == 200 ]] || fail "GET /dashboard answered $code"
grep -qi '<html' "$work/body" || fail "GET /dashboard is not an HTML page"
pass "GET /v1/requests, /dashboard"

# 8. the metrics scrape
code=$(request GET /metrics)
[[ $code == 200 ]] || fail "GET /metrics answered $code"
for series in mmrnet_requests_total mmrnet_request_duration_seconds_bucket \
    mmrnet_segment_mode_total mmrnet_image_mc_score_bucket mmrnet_model_info; do
    grep -q "^$series{" "$work/body" || fail "/metrics has no $series series"
done
grep -q '^mmrnet_segment_mode_total{mode="fused"} [1-9]' "$work/body" \
    || fail "/metrics does not count the fused request"
pass "GET /metrics ($(grep -c '^mmrnet_' "$work/body") mmrnet_ samples)"

echo "smoke test passed: $url"
