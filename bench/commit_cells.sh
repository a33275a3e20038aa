#!/usr/bin/env bash
# Commit the benchmark's finished cells as they finish, so a lost machine loses only unfinished ones:
# every EVERY seconds, regenerate the report from the files and commit it with the config.json and metrics.csv
# of each run whose config.json says "finished": true (unfinished runs are resumed from their checkpoints,
# which stay on this machine). Commits only paths under the report folder, whatever else the tree holds.
#   nohup bench/commit_cells.sh bench/manipulation 1200 > commit.log 2>&1 &
set -uo pipefail
dir=${1:-bench/manipulation}
every=${2:-1200}
cd "$(dirname "$0")/.."
while true; do
  done_runs=$(grep -l '"finished": true' "$dir"/runs/*/config.json 2>/dev/null | xargs -r -n1 dirname)
  if [ -n "$done_runs" ]; then
    .venv/bin/testbed report "$dir" > /dev/null 2>&1 || echo "report failed $(date -u +%T)"
    paths=("$dir/.gitignore" "$dir/preset.json" "$dir/report.md" "$dir/results.csv")
    for f in "$dir"/success.* "$dir"/profiles.*; do [ -e "$f" ] && paths+=("$f"); done
    for r in $done_runs; do paths+=("$r/config.json" "$r/metrics.csv"); done
    for try in 1 2 3; do  # another git command may hold the index for a moment
      git add -- "${paths[@]}" 2>/dev/null && break
      sleep 5
    done
    n=$(echo "$done_runs" | wc -l)
    if ! git diff --cached --quiet -- "$dir"; then
      git commit -q -m "bench/manipulation: $n finished cells, report regenerated" -- "$dir" && echo "committed $n $(date -u +%T)"
    fi
  fi
  sleep "$every"
done
