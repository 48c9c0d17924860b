#!/usr/bin/env bash
# Renders a report page (`vbt report`'s DIR/index.html) in headless Chromium and checks that every
# figure loaded: prints "N/M images loaded", writes a screenshot (default: beside the page, .png),
# exits 0 when every image decoded, 1 when one did not, 2 on bad usage or no Chromium.
#   tools/check_report.sh runs/s-shape-vbt-mpc/report/index.html [SHOT.png]
# Chromium: Debian's package (apt-get install chromium); CHROMIUM=/path/to/binary for another.
set -euo pipefail
if [ $# -lt 1 ] || [ $# -gt 2 ]; then
  echo "usage: $0 DIR/index.html [SHOT.png]" >&2
  exit 2
fi
page=$1
if [ ! -f "$page" ]; then
  echo "$0: $page: no such file" >&2
  exit 2
fi
page=$(cd "$(dirname "$page")" && pwd)/$(basename "$page")
shot=${2:-${page%.html}.png}
browser=${CHROMIUM:-}
if [ -z "$browser" ]; then
  for name in chromium chromium-browser google-chrome; do
    if command -v "$name" >/dev/null 2>&1; then browser=$name; break; fi
  done
fi
if [ -z "$browser" ]; then
  echo "$0: no Chromium found (apt-get install chromium, or set CHROMIUM)" >&2
  exit 2
fi
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
# --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start.
flags=(--headless --no-sandbox --disable-gpu --hide-scrollbars --no-first-run --user-data-dir="$profile")
# The page counts its decoded images on load into <body data-images-loaded="N/M">; the DOM is
# dumped after the load event.
dom=$(timeout 60 "$browser" "${flags[@]}" --dump-dom "file://$page" 2>/dev/null) || {
  echo "$0: $browser could not render $page" >&2
  exit 2
}
count=$(printf '%s' "$dom" | grep -o 'data-images-loaded="[0-9]*/[0-9]*"' | head -1 | grep -o '[0-9]*/[0-9]*' || true)
if [ -z "$count" ]; then
  echo "$page: the page did not report its images (not a vbt report page, or its script did not run)"
  exit 1
fi
timeout 60 "$browser" "${flags[@]}" --window-size=1280,10000 --screenshot="$shot" "file://$page" >/dev/null 2>&1 || {
  echo "$0: $browser could not take the screenshot" >&2
  exit 2
}
echo "$count images loaded; screenshot $shot"
loaded=${count%/*}
total=${count#*/}
[ "$total" -gt 0 ] && [ "$loaded" = "$total" ]
