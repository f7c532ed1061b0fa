"""fleetloc.tools: the `fleetloc` command line and the programs around the library, by layer.

- command line: `cli` assembles the commands; each command module adds its own parser
  (`register(subparsers)`) and runs it (`run(args)`, or the `func` its parser sets): `replay_cmd`
  (replay; `replay_g2o`, `replay_log` for a .g2o graph and a server log), `report_cmd` (report
  mrclam|tiers), `report_dmls`, `report_homography`, `report_stereo`, `serve`, `simulate`, `demo`,
  `schema_cmd`; `commands` (the parsers' shared parts, the epilog, the defaults under
  ../shared/data), `options` (the estimation commands' option types), `sources` (replay sources by
  name), `progress`.
- application: `app` (a replay loaded, run and scored, returned as values) and `experiments` (the
  seed papers' studies), printing and writing nothing.
- data: `identify_mrclam_noise`, `identify_tiers_noise`, `holdout_mrclam`, `make_mrclam_sample`,
  `make_tiers_sample` (each also `python -m fleetloc.tools.NAME`).
- training of the DMLS detector: `train_detector`, `eval_detector` (`fleetloc train-detector`,
  `eval-detector`).
- benchmarks: `bench_replay`, `bench_batch`, `bench_graph`, `bench_load`, `bench_flood`
  (`fleetloc bench NAME`).
- operations: `make_certs`, `secure_router` (`fleetloc make-certs`, `secure-router`).

The data, training, benchmark and operations programs stay modules of this package, named by
their group, because deploy/, the docs and users' scripts run them as `python -m
fleetloc.tools.NAME`.
"""
