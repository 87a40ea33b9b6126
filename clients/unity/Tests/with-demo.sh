#!/bin/sh
# with-demo.sh XRLOC COMMAND...: start `XRLOC demo` on a free port, run COMMAND with its stream URL
# appended, stop the demo (by its process id) and exit with COMMAND's status.
set -u
xrloc="$1"; shift
log=$(mktemp -d)/demo.log
"$xrloc" demo --port 0 --tags 3 --rate 50 --seed 12 >"$log" 2>&1 &
pid=$!
trap 'kill -INT $pid 2>/dev/null; wait $pid 2>/dev/null' EXIT
url=""
i=0
while [ -z "$url" ]; do
  if ! kill -0 $pid 2>/dev/null || [ $i -gt 1200 ]; then
    echo "xrloc demo did not start:"; cat "$log"; exit 1
  fi
  url=$(sed -n 's/^ *stream *\(ws:[^ ]*\).*/\1/p' "$log")
  i=$((i + 1)); sleep 0.1
done
"$@" "$url"
