"""The worked example of a sweep spec, shown by ``visplan sweep --help`` (no imports, so the
help stays light)."""

EXAMPLE = """\
example SPEC (TOML; the same keys in JSON):

  name = "fov-gain"
  time_limit_s = 120          # a run still going after this is stopped

  [[blocks]]                  # a block: scenarios x planners x grid
  planners = ["cvf", "naive", "gvg", "straight"]
  scenarios = [
    { random = { kinds = ["crossing", "opposite"], count = 25, seed = 0 } },
    { bundled = "fig11_one_obstacle" },
  ]
  [blocks.grid]               # one value, or a list to sweep
  "camera.half_fov_h" = [0.6, 0.8]
  "planner.gain" = [0.5, 1.0, 2.0]
  "planner.t_max" = 60.0

  [[blocks]]                  # the CVF from every admissible start of a grid
  planners = ["cvf"]
  start_grid = { scenario = { bundled = "fig13_two_pois" }, spacing_m = 0.5 }

Scenario entries: { bundled = NAME }, { file = PATH } (from the spec's folder),
{ random = { kinds, count, seed, obstacles = [1, 5] } } (one PoI), or
{ random_multi = { pois = 2, count, seed, obstacles = [0, 4] } } (several watched together).
A planner is a registered name or module:function (a controller factory).
Rows go to DIR/rows-*.parquet as they arrive; `visplan sweep-report DIR` summarises them.
See docs/sweeps.md.
"""
