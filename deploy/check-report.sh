#!/usr/bin/env bash
# Opens a Telefield HTML report (telefield demo's or the study's report.html) in a real
# headless browser, Debian's Chromium: every figure must render (the page counts the
# figures that drew, with a box and shapes, into its title) and nothing may reach the
# browser's console (no error, no warning, no log). Writes a screenshot beside it (or
# to the second argument). Installs chromium from Debian's packages where it is missing.
#
#   deploy/check-report.sh REPORT.html [SCREENSHOT.png]
set -euo pipefail
report=$(realpath "$1")
shot=${2:-${report%.html}.png}
command -v chromium >/dev/null || { apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
# Without the background-networking flags Chromium keeps trying hosts this closed
# network refuses; a fresh profile each run.
flags=(--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking
    --disable-component-update --disable-sync --user-data-dir="$profile" --virtual-time-budget=5000)
dom=$(timeout 120 chromium "${flags[@]}" --enable-logging=stderr --v=0 --dump-dom "file://$report" 2>"$profile/log")
title=$(grep -o '<title>[^<]*</title>' <<<"$dom" | head -1 | sed 's/<[^>]*>//g')
console=$(grep 'CONSOLE' "$profile/log" || true)
timeout 120 chromium "${flags[@]}" --window-size=1500,4200 --screenshot="$shot" "file://$report" 2>/dev/null
echo "$report: $title; screenshot $shot"
if [[ ! "$title" =~ ^rendered\ ([0-9]+)\ of\ ([0-9]+)\ figures$ ]] || [ "${BASH_REMATCH[1]}" != "${BASH_REMATCH[2]}" ] \
    || [ "${BASH_REMATCH[2]}" = 0 ]; then
    echo "not every figure rendered (the page says: ${title:-nothing})" >&2
    exit 1
fi
if [ -n "$console" ]; then
    echo "the page wrote to the browser's console:" >&2
    echo "$console" >&2
    exit 1
fi
[ -s "$shot" ] || { echo "no screenshot was written" >&2; exit 1; }
