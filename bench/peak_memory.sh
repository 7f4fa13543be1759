#!/usr/bin/env bash
# Peak resident memory of a command, split as the kernel counts it:
# anonymous (what the process allocated) and file-backed (mapped files,
# such as a memory-mapped recording), in KB, sampled from /proc every 0.1 s.
# Usage: bench/peak_memory.sh COMMAND [ARGS...]   (its output is discarded)
set -uo pipefail
"$@" > /dev/null 2>&1 &
pid=$!
anon=0
file=0
while kill -0 "$pid" 2> /dev/null; do
  a=$(awk '/^RssAnon/ {print $2}' "/proc/$pid/status" 2> /dev/null)
  f=$(awk '/^RssFile/ {print $2}' "/proc/$pid/status" 2> /dev/null)
  [ -n "$a" ] && [ "$a" -gt "$anon" ] && anon=$a
  [ -n "$f" ] && [ "$f" -gt "$file" ] && file=$f
  sleep 0.1
done
wait "$pid"
echo "{\"exit\": $?, \"anon_peak_kb\": $anon, \"file_peak_kb\": $file}"
