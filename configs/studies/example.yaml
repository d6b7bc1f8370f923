# An example study for `tensorhand batch` (see tensorhand/batch/study.py).
#
# Try it on rendered sessions:
#   for s in 1 2 3; do tensorhand render-session renders/study/s$s --frames 60 --board-frames 40 --seed $s; done
#   tensorhand batch configs/studies/example.yaml --out renders/study_out
#
# Paths and globs are relative to this file's folder. Each session is written to
# DIR/<name>/ exactly as `tensorhand process` writes it (name: the session's folder
# name unless given), plus DIR/study.parquet and DIR/study_report.csv/.json.

defaults:              # tensorhand process's options, flag names without the dashes
  plots: false         # switches take true/false (plots: false is --no-plots; no-plots: true too)
  chunk-frames: 64

sessions:
  - ../../renders/study/s*/session.yaml      # a glob: every session it matches
  - path: ../../renders/study/s1             # a session folder (its session.yaml) with its own name
    name: s1_downscaled                      # and per-session overrides
    detect-downscale: 2
