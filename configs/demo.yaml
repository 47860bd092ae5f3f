# Settings for `make demo` (scripts/demo.sh): a shorter FPS sweep so the demo finishes in a few minutes.
eval:
  sweep_frames: 3
