#!/usr/bin/env bash
# Regenerate every picture and generated table of the README (run from the repository root).
set -euo pipefail
mkdir -p docs out
# the paper's figures: its point estimator (sshao's default visibility is the bitmask)
warp-sshao render figure1 --compare ssao,sshao,gt --visibility points --width 320 --height 240 --out docs/figure1_compare.png
warp-sshao render figure1 --method sshao --visibility points --width 640 --height 480 --out docs/figure1_sshao.png
warp-sshao inspect figure1 --pixel 160,200 250,150 --lobe-scale 2.5 --visibility points --screenshot docs/inspect_figure1.png
warp-sshao validate figure1 corner --out out/val --readme README.md
cp out/val/error_cost_figure1.png out/val/grid_figure1.png docs/
warp-sshao bench --json docs/bench.json --readme README.md | tee docs/bench.txt
python tools/settings_table.py docs/settings.md
